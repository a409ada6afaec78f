# Alerts on the metrics contract of rode's distributed trainer and clustering service.
groups:
  - name: rode
    rules:
      - alert: RodeNoProgress
        # No env step in 10 minutes while the trainer's series exist: actors are stuck, the
        # rate limiter is blocking on a dead learner, or the driver hangs.
        expr: sum by (run) (increase(ray_rode_env_steps_total[10m])) == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "rode run {{ $labels.run }}: no env steps for 10 minutes"

      - alert: RodeLearnerStalled
        expr: sum by (run) (increase(ray_rode_learner_updates_total[10m])) == 0
          and sum by (run) (increase(ray_rode_env_steps_total[10m])) > 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "rode run {{ $labels.run }}: episodes arrive but the learner has not updated for 10 minutes"

      - alert: RodeActorRestartsClimbing
        # An occasional restart is what fault tolerance is for; a steady stream is a crash loop.
        expr: sum by (run) (increase(ray_rode_actor_restarts_total[15m])) > 3
        labels:
          severity: warning
        annotations:
          summary: "rode run {{ $labels.run }}: {{ $value }} rollout actor restarts in 15 minutes"

      - alert: RodeClusteringDown
        # Training continues on the current role spaces, but roles stop adapting.
        expr: up{job="clustering"} == 0 or rode_clustering_serving == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "clustering service {{ $labels.instance }} is down or NOT_SERVING"

      - alert: RodeClusteringFailures
        # The learner's side of the same failure: fits it could not get (it keeps its spaces).
        expr: max by (run) (delta(ray_rode_clustering_failures[10m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "rode run {{ $labels.run }}: role refits are failing"

      - alert: RodePolicyLagHigh
        # Episodes acted with weights more than 8 versions behind the learner make replay
        # off-policy beyond what the design budgets for.
        expr: |
          histogram_quantile(0.9, sum by (run, le) (rate(ray_rode_policy_lag_bucket[5m]))) > 8
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "rode run {{ $labels.run }}: p90 policy lag {{ $value }} versions (> 8)"

      - alert: RodeValuesDiverging
        # Greedy Q_tot above the discounted return that followed, averaged over the steps of
        # the evaluation episodes (rode eval --values). Checkpoints that had learned sat at
        # -2.4 to +0.6; runs that did not learn at +2.8 to +15, the worst (RODE on 6h_vs_8z)
        # above 10 for hours (benchmarks/results/REPORT.md, value estimates). 10 flags only those.
        expr: max by (run) (ray_rode_test_overestimate) > 10
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "rode run {{ $labels.run }}: greedy Q_tot exceeds the return by {{ $value }}: the values are diverging"
