"""The ``rode bench`` measurements: one env, one rollout actor, one learner update."""
