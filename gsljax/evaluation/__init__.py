"""Scoring policies the paper's way: the batched rollout engine (:mod:`.rollout`), the scores with standard
errors (:mod:`.scores`), the evaluator CLI (:mod:`.evaluate`), the mismatch study (:mod:`.robustness`) and the
comparison of finished training runs (:mod:`.compare`)."""
