"""The learned planners' step, shared by every caller: a batch of Scenes → global-frame plans, candidates, scores
and timings (`policy_step`), the one process-wide model cache (`model_cache`) and the RAPiD bundle folder
(`bundle`). The harness planners, the nuPlan devkit planners and the replay-buffer rollout wrap it thinly."""
