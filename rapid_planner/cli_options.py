"""Command-line options generated from the stages' config dataclasses, and the options every command spells alike.

A config field `name` becomes `--name` with `_` → `-` (booleans: `--name` / `--no-name`); its help is the field's
one-line comment in the dataclass source, its type and default the field's. `--config recipe.yaml` loads a stage's
settings (yaml keys = field names, unknown keys are an error naming the file and the key); flags given on the
command line override the recipe, the recipe overrides the dataclass defaults. The machine-side settings (`--device`,
`--workers`, `--progress`) are not part of a recipe and are spelled the same by every command:

    --device      auto (cuda when torch sees a GPU, else cpu) | cpu | cuda[:i]     resolved by `resolve_device`
    --workers     parallel worker processes
    --no-progress no progress bar
    --checkpoint  a RAPiD bundle folder (teacher.pt, student.pt, critic.pt); --teacher / --student / --critic PATH
                  name single files and win over the bundle's

This module is light: building the parser imports no torch (the dataclasses live in torch-free modules).
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import io
import tokenize
import typing
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence

from rapid_planner.policy.bundle import BUNDLE_FILES

DEVICE_DEFAULT = "auto"  # every command's --device: cuda when torch sees a GPU, else cpu
WORKERS_DEFAULT = 1  # every command's --workers: in this process
MACHINE_FIELDS = ("device", "workers", "progress")  # config fields set by the common options, never by a recipe
ROLE_HELP = {
    "teacher": "teacher checkpoint (an official DiffusionPlanner folder or our teacher.pt)",
    "student": "student checkpoint (rapid distill's student.pt)",
    "critic": "critic checkpoint (rapid train-critic's critic.pt)",
}


class RecipeError(SystemExit):
    """A `--config` recipe that cannot be used; the message names the file and the key."""


# ---------------------------------------------------------------------------------------------- reading dataclasses
@functools.lru_cache(maxsize=None)
def field_comments(cls: type) -> Dict[str, str]:
    """{field name: the one-line comment after its declaration} of a dataclass, read from its source."""
    source = inspect.getsource(cls)
    comments = {tok.start[0]: tok.string.lstrip("#").strip()
                for tok in tokenize.generate_tokens(io.StringIO(source).readline) if tok.type == tokenize.COMMENT}
    tree = ast.parse(source)
    body = next(node for node in tree.body if isinstance(node, ast.ClassDef)).body
    return {node.target.id: comments[node.end_lineno] for node in body
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.end_lineno in comments}


@dataclasses.dataclass(frozen=True)
class FieldType:
    """How a field's values are read: the element type, whether None is allowed, whether it is a sequence."""

    base: type
    optional: bool = False
    sequence: Optional[type] = None  # tuple or list for sequence fields


@functools.lru_cache(maxsize=None)
def field_types(cls: type) -> Dict[str, FieldType]:
    """{field name: FieldType} from the dataclass's annotations."""
    out = {}
    for name, tp in typing.get_type_hints(cls).items():
        optional = False
        if typing.get_origin(tp) is typing.Union and type(None) in typing.get_args(tp):
            optional = True
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        sequence = None
        if typing.get_origin(tp) in (tuple, list):
            sequence = typing.get_origin(tp)
            tp = typing.get_args(tp)[0]
        out[name] = FieldType(tp, optional, sequence)
    return out


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return dataclasses.MISSING


def flag(name: str) -> str:
    """The option of a config field: `--name-with-dashes`."""
    return "--" + name.replace("_", "-")


# ---------------------------------------------------------------------------------------------- the generator
def add_config_arguments(parser: argparse.ArgumentParser, cls: type, fields: Optional[Sequence[str]] = None,
                         skip: Sequence[str] = (), choices: Optional[Mapping[str, Sequence[str]]] = None,
                         required: Sequence[str] = (), recipe: bool = True) -> None:
    """One option per field of the dataclass `cls` (all fields, or `fields` in that order; not `skip` nor the
    machine fields, which `add_machine_arguments` adds), help = the field's comment, plus `--config RECIPE`.
    `required`: fields with a dataclass default that a run must still be given (on the command line or in the recipe).

    The options default to "not given" (argparse.SUPPRESS); `config_from_args` fills in the recipe and the
    dataclass defaults, so a recipe value is overridden only by a flag that was typed.
    """
    comments, types, choices = field_comments(cls), field_types(cls), dict(choices or {})
    by_name = {f.name: f for f in dataclasses.fields(cls)}
    names = [n for n in (fields if fields is not None else by_name) if n not in skip and n not in MACHINE_FIELDS]
    for name in names:
        kind, default = types[name], _default(by_name[name])
        shown = "required" if default is dataclasses.MISSING or name in required else f"default: {_shown(default)}"
        text = f"{comments.get(name, name)} ({shown})".replace("%", "%%")
        option = dict(dest=name, default=argparse.SUPPRESS, help=text)
        if kind.base is bool:
            parser.add_argument(flag(name), action=argparse.BooleanOptionalAction, **option)
            continue
        option.update(type=kind.base, metavar={int: "N", float: "X"}.get(kind.base, name.upper()))
        if name in choices:
            option.update(choices=list(choices[name]), metavar=None)
        if kind.sequence is not None:
            option.update(nargs="+")
        parser.add_argument(flag(name), **option)
    if recipe and parser.get_default("recipe_fields") is None:
        parser.add_argument("--config", metavar="RECIPE", default=None,
                            help="a yaml file of this stage's settings (keys: the option names with _, e.g. "
                                 "batch_size: 32); options given here override it")
    parser.set_defaults(recipe_fields=tuple(parser.get_default("recipe_fields") or ()) + tuple(names),
                        required_fields=tuple(parser.get_default("required_fields") or ()) + tuple(required))


def _shown(value: Any) -> str:
    if value == "":
        return "none"
    if isinstance(value, (tuple, list)):
        return " ".join(map(str, value))
    return str(value)


def load_recipe(path: str, cls: type, allowed: Sequence[str]) -> Dict[str, Any]:
    """The settings of a recipe file for the fields `allowed` of `cls`, typed as the fields are."""
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as error:
        raise RecipeError(f"recipe {path}: cannot read it ({error})") from error
    except yaml.YAMLError as error:
        raise RecipeError(f"recipe {path}: not valid yaml ({error})") from error
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise RecipeError(f"recipe {path}: expected a mapping of setting: value, got {type(data).__name__}")
    types = field_types(cls)
    out = {}
    for key, value in data.items():
        if key not in allowed:
            raise RecipeError(f"recipe {path}: unknown key {key!r} (this command's settings: "
                              f"{', '.join(sorted(allowed))})")
        out[key] = _typed(value, types[key], path, key)
    return out


def _typed(value: Any, kind: FieldType, path: str, key: str) -> Any:
    if value is None:
        if kind.optional:
            return None
        raise RecipeError(f"recipe {path}: {key} may not be null")
    if kind.sequence is not None:
        items = value if isinstance(value, list) else [value]
        return kind.sequence(_typed(v, FieldType(kind.base), path, key) for v in items)
    if kind.base is bool:
        if not isinstance(value, bool):
            raise RecipeError(f"recipe {path}: {key} must be true or false, got {value!r}")
        return value
    if kind.base is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if kind.base in (int, str) and isinstance(value, kind.base) and not isinstance(value, bool):
        return value
    raise RecipeError(f"recipe {path}: {key} must be {kind.base.__name__}, got {value!r}")


def config_values(cls: type, args: argparse.Namespace) -> Dict[str, Any]:
    """The settings of `cls` given on the command line, over those of the `--config` recipe (no defaults)."""
    names = [f.name for f in dataclasses.fields(cls) if f.name in getattr(args, "recipe_fields", ())]
    values = load_recipe(args.config, cls, getattr(args, "recipe_fields", ())) if getattr(args, "config", None) else {}
    values = {k: v for k, v in values.items() if k in names}
    values.update({name: getattr(args, name) for name in names if hasattr(args, name)})
    return values


def config_from_args(cls: type, args: argparse.Namespace, command: str, **fixed: Any) -> Any:
    """An instance of `cls`: dataclass defaults ← the recipe ← the typed flags ← `fixed` (glue-set fields)."""
    values = {**config_values(cls, args), **fixed}
    required = getattr(args, "required_fields", ())
    missing = [f.name for f in dataclasses.fields(cls)
               if (_default(f) is dataclasses.MISSING or f.name in required) and values.get(f.name) in (None, "")]
    if missing:
        raise SystemExit(f"rapid {command}: {', '.join(flag(n) for n in missing)} required (on the command line or "
                         f"in the --config recipe)")
    try:
        return cls(**values)
    except ValueError as error:
        raise SystemExit(f"rapid {command}: {error}") from error


def config_command_line(command: str, config: Any, **given: Any) -> str:
    """The `rapid <command>` line that reproduces `config` (every field spelled out after the `given` options)."""
    parts = ["rapid", command]
    for key, value in given.items():
        if value is not None:
            parts += [flag(key), str(value)]
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, bool):
            parts.append(flag(f.name) if value else "--no-" + f.name.replace("_", "-"))
        elif value != "":
            parts += [flag(f.name), str(value)]
    return " ".join(parts)


# ---------------------------------------------------------------------------------------------- common options
def add_machine_arguments(parser: argparse.ArgumentParser, device: bool = True, workers: bool = False,
                          progress: bool = False) -> None:
    """`--device`, `--workers`, `--progress/--no-progress`: one spelling, one default, in every command."""
    if device:
        parser.add_argument("--device", default=DEVICE_DEFAULT,
                            help="torch device: auto (cuda when available, else cpu), cpu, cuda, cuda:1, ... "
                                 "(default: %(default)s)")
    if workers:
        parser.add_argument("--workers", type=int, default=WORKERS_DEFAULT, metavar="N",
                            help="parallel worker processes (1: in this process; default: %(default)s)")
    if progress:
        parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                            help="progress bar (default: on)")


def resolve_device(device: Optional[str]) -> str:
    """The torch device of `--device` (auto → cuda when torch sees a GPU, else cpu)."""
    from rapid_planner.policy.model_cache import resolve_device as resolve

    return resolve(device)


def add_max_scenarios(parser: argparse.ArgumentParser, how: str) -> None:
    """`--max-scenarios N` (every command that can take fewer scenarios spells it so); `how` says which ones."""
    parser.add_argument("--max-scenarios", type=int, default=None, metavar="N",
                        help=f"at most N scenarios: {how} (default: all)")


def add_checkpoint_arguments(parser: argparse.ArgumentParser, roles: Sequence[str] = ("teacher", "student",
                                                                                      "critic")) -> None:
    """`--checkpoint BUNDLE` and one `--<role> PATH` per role (roles that are config fields are left out here)."""
    parser.add_argument("--checkpoint", default=None, metavar="BUNDLE",
                        help="a RAPiD bundle folder (teacher.pt, student.pt, critic.pt): the checkpoint of every "
                             "role not named on its own")
    for role in roles:
        parser.add_argument(f"--{role}", default=None, metavar="PATH", help=f"{ROLE_HELP[role]}; wins over the "
                                                                              f"bundle's {BUNDLE_FILES[role]}")


def checkpoint_paths(command: str, bundle: Optional[str], given: Mapping[str, Optional[str]],
                     required: Sequence[str] = (), must_exist: bool = False) -> Dict[str, Optional[str]]:
    """{role: path} for the roles of `given`: the given path, else the bundle's file when it holds one, else None.

    :param must_exist: also refuse a given path that does not exist (commands that take no "untrained:" teacher).
    :raises SystemExit: the bundle is not a folder, a `required` role has no checkpoint (the message says which
        option provides it), or (`must_exist`) a given path does not exist.
    """
    paths = {role: (str(path) if path not in (None, "") else None) for role, path in given.items()}
    if bundle:
        root = Path(bundle).expanduser()
        if not root.is_dir():
            raise SystemExit(f"rapid {command}: --checkpoint {bundle}: not a folder (a RAPiD bundle holds "
                             f"{', '.join(BUNDLE_FILES.values())})")
        for role, path in paths.items():
            if path is None and (root / BUNDLE_FILES[role]).is_file():
                paths[role] = str(Path(bundle) / BUNDLE_FILES[role])
    missing = [role for role in required if paths.get(role) is None]
    if missing:
        where = f" (the bundle {bundle} holds no {', '.join(BUNDLE_FILES[r] for r in missing)})" if bundle else ""
        raise SystemExit(f"rapid {command}: needs {' and '.join(f'--{r} PATH' for r in missing)} or --checkpoint "
                         f"BUNDLE{where}")
    for role, path in paths.items():
        if must_exist and path is not None and not Path(path).exists():
            raise SystemExit(f"rapid {command}: {role} checkpoint {path} does not exist")
    return paths

