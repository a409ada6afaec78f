"""Ray metrics, all prefixed ``rode_`` (exported by Ray's metrics agent as ``ray_rode_*``).

Created lazily inside each Ray process that reports; tags: ``map`` and ``run``.
"""

from __future__ import annotations

from functools import cache

from ray.util.metrics import Counter, Gauge, Histogram

TAGS = ("map", "run")

COUNTERS = {
    "rode_env_steps": "env steps collected by rollout workers",
    "rode_episodes": "episodes inserted into replay",
    "rode_learner_updates": "learner updates",
    "rode_actor_restarts": "rollout workers restarted after dying",
}
GAUGES = {
    "rode_replay_size": "episodes in replay",
    "rode_samples_per_insert": "episodes sampled per episode inserted, so far",
    "rode_samples_per_insert_target": "target samples per insert",
    "rode_epsilon": "exploration epsilon",
    "rode_train_win_rate": "win rate of recent training episodes",
    "rode_test_win_rate": "greedy evaluation win rate",
    "rode_train_return": "return of recent training episodes",
    "rode_test_return": "greedy evaluation return",
    "rode_test_overestimate": "greedy Q_tot minus the discounted return that followed",
    "rode_td_loss": "action TD loss",
    "rode_role_td_loss": "role TD loss",
    "rode_encoder_loss": "forward-model loss",
    "rode_weight_version": "version of the published weights",
    "rode_role_space_version": "version of the role action spaces",
    "rode_registry_versions": "checkpoint versions saved by this run",
    "rode_checkpoint_env_steps": "env steps of the latest checkpoint",
    "rode_clustering_failures": "role refits that found the clustering service down",
}


@cache
def counter(name: str) -> Counter:
    if name == "rode_role_selections":
        return Counter(name, "role selections at role boundaries", tag_keys=(*TAGS, "role"))
    return Counter(name, COUNTERS[name], tag_keys=TAGS)


@cache
def gauge(name: str) -> Gauge:
    return Gauge(name, GAUGES[name], tag_keys=TAGS)


@cache
def policy_lag() -> Histogram:
    return Histogram(
        "rode_policy_lag",
        "learner weight version minus the version that collected the episode",
        boundaries=[0.5, 1, 2, 4, 8, 16, 32],
        tag_keys=TAGS,
    )


@cache
def update_latency() -> Histogram:
    return Histogram(
        "rode_update_latency_seconds",
        "wall time of one learner update",
        boundaries=[0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5],
        tag_keys=TAGS,
    )
