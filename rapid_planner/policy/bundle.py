"""A RAPiD checkpoint bundle: one folder that holds the three networks the planner loads.

```
<bundle>/teacher.pt   the frozen DiffusionPlanner teacher, kind "teacher" (`rapid train-teacher` writes it)
<bundle>/student.pt   the consistency student, kind "student"            (`rapid distill` writes it)
<bundle>/critic.pt    the IQL critic, kind "critic"                      (`rapid train-critic` writes it)
```
`planner.rapid.checkpoint=<bundle>` names the folder; an explicit `teacher_checkpoint` / `student_checkpoint` /
`critic_checkpoint` takes precedence over the bundle's file of that role (e.g. an official teacher folder with a
bundle's student and critic). `critic.pt` may be absent when the selection needs no critic ("random", "none").

This module never imports nuplan-devkit.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Tuple

TEACHER_FILE = "teacher.pt"  # the teacher inside a bundle
STUDENT_FILE = "student.pt"  # the student inside a bundle
CRITIC_FILE = "critic.pt"  # the critic inside a bundle
BUNDLE_FILES: Dict[str, str] = {"teacher": TEACHER_FILE, "student": STUDENT_FILE, "critic": CRITIC_FILE}


class BundleError(FileNotFoundError):
    """A checkpoint bundle folder, or a file it should hold, does not exist."""


def _given(value: Optional[object]) -> Optional[str]:
    """None for an unset path (None, "", or hydra's "???"), else the path as a string."""
    if value is None or str(value) in ("", "???"):
        return None
    return str(value)


def resolve_checkpoints(checkpoint: Optional[object] = None, teacher: Optional[object] = None,
                        student: Optional[object] = None, critic: Optional[object] = None,
                        critic_required: bool = True) -> Tuple[str, str, Optional[str]]:
    """(teacher, student, critic) paths: the explicit ones, the rest from the bundle folder `checkpoint`.

    :param checkpoint: a bundle folder (see the module docstring) or None.
    :param teacher, student, critic: explicit paths; each wins over the bundle's file of that role.
    :param critic_required: False when the selection needs no critic: a bundle without critic.pt then gives None.
    :raises ValueError: neither a bundle nor explicit teacher and student paths were given.
    :raises BundleError: the bundle folder, or a file needed from it, does not exist (names folder and file).
    """
    paths = {"teacher": _given(teacher), "student": _given(student), "critic": _given(critic)}
    folder = _given(checkpoint)
    if folder is None:
        missing = [role for role in ("teacher", "student") if paths[role] is None]
        if missing:
            raise ValueError("RAPiDPlanner needs a checkpoint bundle (planner.rapid.checkpoint=<folder holding "
                             f"{TEACHER_FILE}, {STUDENT_FILE}, {CRITIC_FILE}>) or explicit paths "
                             f"({', '.join(f'planner.rapid.{r}_checkpoint=<path>' for r in missing)})")
        if critic_required and paths["critic"] is None:
            raise ValueError("RAPiDPlanner with selection='critic' or 'cascade' needs a critic: planner.rapid.checkpoint="
                             "<bundle folder> or planner.rapid.critic_checkpoint=<path>")
        return paths["teacher"], paths["student"], paths["critic"]

    root = Path(folder).expanduser()
    if not root.is_dir():
        raise BundleError(f"RAPiD checkpoint bundle {root}: not a folder (expected a folder holding "
                          f"{TEACHER_FILE}, {STUDENT_FILE} and {CRITIC_FILE})")
    for role, name in BUNDLE_FILES.items():
        if paths[role] is not None:
            continue
        path = root / name
        if path.is_file():
            paths[role] = str(path)
        elif role != "critic" or critic_required:
            hint = "" if role != "critic" else (" (needed by selection='critic' and 'cascade'; or set "
                                                "planner.rapid.critic_checkpoint)")
            raise BundleError(f"RAPiD checkpoint bundle {root}: {name} is missing{hint}")
    return paths["teacher"], paths["student"], paths["critic"]
