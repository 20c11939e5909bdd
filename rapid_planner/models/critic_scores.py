"""What a critic with sub-score heads ranks by (torch-free: the command line offers these as choices; issue 18).

The modified PDM score of a plan in its candidate set is

    PDM = Π_{m ∈ MULTIPLIERS} m · (w_EP·EP + Σ_{t ∈ WEIGHTED} w_t·t) / (w_EP + Σ w_t),  EP = progress / best progress

(`scoring.pdm_scorer.aggregate`). `models.critic` can give a critic one head per sub-score, m̂ ∈ (0, 1) its
predicted value, and `CriticConfig.score` combines them:

    "q"                       Q̄ = ½(Q1 + Q2)                                      (the paper)
    "multipliers_x_q"         Π_m m̂ · max(Q̄, 0)
    "multipliers_x_progress"  Π_m m̂ · max(route progress at `progress_time`, 0)
    "pdm"                     the formula above with every sub-score predicted and EP the route progress over the
                              best of the candidate set (the set is the K axis of the query)
"""

# the scorer's multipliers; "centerline" is [LANE], which only the run-time selection's rules (`scoring.config.
# run_time_selection`, a buffer of `--scorer run_time`) turn on: on the reward's buffers it is 1 for every plan
MULTIPLIERS = ("no_collision", "drivable_area", "driving_direction", "speed_limit", "centerline")
WEIGHTED = ("ttc", "comfort", "lane_following", "proximity")  # its weighted terms besides progress, in `pdm_weights`
HEAD_SUBSCORES = MULTIPLIERS + WEIGHTED  # the sub-scores a head may predict
SCORES = ("q", "multipliers_x_q", "multipliers_x_progress", "pdm")  # what `Critic.q` may return

__all__ = ["MULTIPLIERS", "WEIGHTED", "HEAD_SUBSCORES", "SCORES"]
