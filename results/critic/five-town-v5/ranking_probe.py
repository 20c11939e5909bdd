"""Loss probe: MSE + centred within-state (shipped) vs pairwise ranking losses; held-out Spearman on all / students."""
import sys, time, random
import numpy as np, torch
from rapid_planner.training.replay_buffer import load_buffer, ALT_KINDS
from rapid_planner.training.iql import critic_config_for, buffer_interactions
from rapid_planner.training.iql_config import IQLConfig
from rapid_planner.models.critic import Critic, action_features
from rapid_planner.rank_correlation import spearman
from rapid_planner.features.plan_interactions import INTERACTION_FEATURES
torch.set_num_threads(int(sys.argv[3]))
buf = load_buffer(sys.argv[1])
per = buf.with_progress_per_state()
critic = Critic(critic_config_for(buf, IQLConfig(interactions=True, interaction_features=list(INTERACTION_FEATURES))))
inter = buffer_interactions(critic, buf)
I = torch.cat([inter["interaction"][:, None], inter["alt_interaction"]], 1).float()
A = torch.cat([buf.action[:, None].float(), buf.alt_action.float()], 1)
X = {"I": I, "E": buf.ego_dynamics.float()[:, None].expand(-1, 34, -1),
     "A": action_features(A, critic.action_origin, 10., 100.)}
R = torch.cat([per.reward[:, None], per.alt_reward], 1)
student = torch.cat([torch.zeros(len(buf), 1, dtype=torch.bool), buf.alt_kind == ALT_KINDS.index("student")], 1)
ids = sorted(set(buf.scenario.tolist()))
held = set(random.Random(0).sample(ids, int(round(0.1 * len(ids)))))
hm = torch.tensor([int(s) in held for s in buf.scenario.tolist()])
def ev(q, mask, sub=None):
    rho, gain, gap = [], 0.0, 0.0
    for qi, ri, si in zip(q[mask], R[mask], student[mask]):
        if sub is not None: qi, ri = qi[si], ri[si]
        if float(ri.std(unbiased=False)) >= 0.02: rho.append(spearman(qi, ri))
        gain += float(ri[qi.argmax()] - ri.mean()); gap += float(ri.max() - ri.mean())
    return round(float(np.median([x for x in rho if np.isfinite(x)])), 3), round(gain / gap, 3)
def fit(groups, loss_kind, steps=3000, h=128):
    torch.manual_seed(0)
    x = torch.cat([X[g] for g in groups], -1)
    tr = x[~hm].reshape(-1, x.shape[-1]); m, s = tr.mean(0), tr.std(0).clamp_min(1e-6)
    x = ((x - m) / s).clamp(-8, 8)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[-1], h), torch.nn.LayerNorm(h), torch.nn.SiLU(),
                              torch.nn.Linear(h, h), torch.nn.LayerNorm(h), torch.nn.SiLU(), torch.nn.Linear(h, 1))
    opt = torch.optim.AdamW(net.parameters(), 3e-4)
    idx = torch.nonzero(~hm)[:, 0]
    for _ in range(steps):
        b = idx[torch.randint(len(idx), (64,))]
        q = net(x[b]).squeeze(-1); r = R[b]
        loss = ((q - r) ** 2).mean()
        if "c" in loss_kind:
            loss = loss + 4 * (((q - q.mean(1, keepdim=True)) - (r - r.mean(1, keepdim=True))) ** 2).mean()
        if "p" in loss_kind:  # pairwise logistic on every ordered pair that differs
            dq = q[:, :, None] - q[:, None, :]; dr = r[:, :, None] - r[:, None, :]
            w = (dr > 0.005).float() * (dr.clamp_min(0) if "d" in loss_kind else 1.0)
            loss = loss + float(loss_kind.split("p")[1].strip("d") or 1) * (torch.nn.functional.softplus(-dq / 0.05) * w).sum() / w.sum().clamp_min(1)
        opt.zero_grad(); loss.backward(); opt.step()
    with torch.no_grad():
        q = torch.cat([net(x[i:i + 512]).squeeze(-1) for i in range(0, len(x), 512)])
    return ev(q, hm), ev(q, hm, True), ev(q, ~hm)
for spec in sys.argv[2].split(";"):
    groups, lk = spec.split("@")
    t0 = time.time()
    print(spec, "held all / held students / train all", fit(groups.split(","), lk), f"{time.time() - t0:.0f}s", flush=True)
