"""What a critic with multiplier heads ranks by (torch-free: the command line offers these as choices; issue 18).

The modified PDM score is Π_m multiplier_m · (weighted mean of progress, TTC, comfort); `models.critic` gives a
critic one classifier head per scorer multiplier, p_m = P(multiplier m < 1), and `CriticConfig.score` combines them:

    "q"                       Q̄ = ½(Q1 + Q2)                                      (the paper)
    "multipliers_x_q"         Π_m (1 − p_m) · max(Q̄, 0)
    "multipliers_x_progress"  Π_m (1 − p_m) · max(route progress at `progress_time`, 0)
"""

MULTIPLIERS = ("no_collision", "drivable_area", "driving_direction")  # scorer multipliers a head may predict
SCORES = ("q", "multipliers_x_q", "multipliers_x_progress")  # what `Critic.q` may return

__all__ = ["MULTIPLIERS", "SCORES"]
