"""Can a head learn the scorer's drivable-area verdict from what the critic reads? (issue 18, stop 34)

A state-free classifier (2 × 128 MLP) on the plan-interaction features (all nine), the ego dynamics and the raw action
features of each buffer action, trained to predict the scorer's drivable-area multiplier (DA = 0) stored with the
format-5 buffer (`alt_subscores`); held-out scenarios (10 %) measure it. Prints the held-out AUC and the share of
DA failures it finds at the threshold where it flags as many plans as fail, beside the same for the single feature
rule of `feature_rule_probe.py` (a box corner off route within 4 s).

    python results/critic/five-town-v6/da_probe.py runs/critic-v5/buffer-128 2 [HEAD.pt [SUBSCORE]]

With HEAD.pt the trained head is saved (with its standardisation) for `feature_rule_probe.py --da-head`.
SUBSCORE (default drivable_area) picks another multiplier of `SUBSCORES` to predict (its failure: < 1).
"""
import json
import random
import sys

import numpy as np
import torch

from rapid_planner.features.plan_interactions import INTERACTION_FEATURES
from rapid_planner.models.critic import Critic, action_features
from rapid_planner.rank_correlation import roc_auc
from rapid_planner.training.iql import buffer_interactions, critic_config_for
from rapid_planner.training.iql_config import IQLConfig
from rapid_planner.training.replay_buffer import SUBSCORES, load_buffer


def recall_at_rate(score: np.ndarray, positive: np.ndarray) -> float:
    """Share of the positives among the top-`positives` scores (flagging as many as there are)."""
    k = int(positive.sum())
    return float(positive[np.argsort(-score)[:k]].mean())


def main() -> None:
    torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
    buf = load_buffer(sys.argv[1])
    critic = Critic(critic_config_for(buf, IQLConfig(interactions=True,
                                                     interaction_features=list(INTERACTION_FEATURES))))
    inter = buffer_interactions(critic, buf)
    features = torch.cat([inter["interaction"][:, None], inter["alt_interaction"]], 1).float()  # [N, 34, S·F]
    actions = torch.cat([buf.action[:, None].float(), buf.alt_action.float()], 1)
    x = torch.cat([features, buf.ego_dynamics.float()[:, None].expand(-1, actions.shape[1], -1),
                   action_features(actions, critic.action_origin, 10., 100.)], -1)
    subs = torch.cat([buf.subscores[:, None], buf.alt_subscores], 1)
    target = sys.argv[4] if len(sys.argv) > 4 else "drivable_area"
    fail = (subs[..., SUBSCORES.index(target)] < 1).numpy()  # [N, 34]
    ids = sorted(set(buf.scenario.tolist()))
    held = set(random.Random(0).sample(ids, int(round(0.1 * len(ids)))))
    hm = np.array([int(s) in held for s in buf.scenario.tolist()])
    train = x[~hm].reshape(-1, x.shape[-1])
    mean, std = train.mean(0), train.std(0).clamp_min(1e-6)
    z = ((x - mean) / std).clamp(-8, 8)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(z.shape[-1], 128), torch.nn.LayerNorm(128), torch.nn.SiLU(),
                              torch.nn.Linear(128, 128), torch.nn.LayerNorm(128), torch.nn.SiLU(),
                              torch.nn.Linear(128, 1))
    opt = torch.optim.AdamW(net.parameters(), 3e-4)
    idx = np.nonzero(~hm)[0]
    y = torch.as_tensor(fail, dtype=torch.float32)
    for _ in range(3000):
        b = torch.as_tensor(idx[np.random.default_rng(_).integers(len(idx), size=64)])
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(z[b]).squeeze(-1), y[b])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        logit = torch.cat([net(z[i:i + 512]).squeeze(-1) for i in range(0, len(z), 512)]).numpy()
    name = {n: i for i, n in enumerate(INTERACTION_FEATURES)}
    per_time = features.reshape(*features.shape[:2], -1, len(INTERACTION_FEATURES)).numpy()
    rule = per_time[:, :, :8, name["route_box_margin"]].max(-1)  # the largest corner margin within 4 s
    out = {"target": target, "held-out plans": int(hm.sum() * fail.shape[1]),
           "failures among them": int(fail[hm].sum())}
    for key, s in (("learned head", logit), ("feature rule (corner off route within 4 s)", rule)):
        out[key] = {"auc": round(roc_auc(s[hm].ravel(), fail[hm].ravel()), 3),
                    "recall at the failure rate": round(recall_at_rate(s[hm].ravel(), fail[hm].ravel()), 3),
                    "auc on training scenarios": round(roc_auc(s[~hm].ravel(), fail[~hm].ravel()), 3)}
    print(json.dumps(out, indent=1))
    if len(sys.argv) > 3:
        torch.save({"net": net.state_dict(), "mean": mean, "std": std, "action_origin": critic.action_origin,
                    "report": out}, sys.argv[3])


if __name__ == "__main__":
    main()
