# One training run as a RayJob: KubeRay creates the cluster, submits `rode train` once it is
# ready, and deletes the cluster when the job ends. `kubectl apply -f deploy/kuberay/rayjob.yaml`
# (after clustering.yaml; Redis reachable as `redis`; PVC `rode-checkpoints`, ReadWriteMany).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: rode-train-3m
  labels:
    app.kubernetes.io/name: rode
spec:
  entrypoint: >-
    rode train --map 3m --steps 2000000 --ray-address auto
    --registry redis://redis:6379/0 --artifacts /checkpoints
    --clustering rode-clustering:50051
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600  # time to read the logs before the cluster goes
  activeDeadlineSeconds: 86400
  backoffLimit: 0  # a failed run is resumed by hand (--resume NAME@latest), not retried blindly
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: rode:0.2.0
          imagePullPolicy: IfNotPresent
  rayClusterSpec:
    rayVersion: "2.60.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        metrics-export-port: "8080"
        num-cpus: "1"
        object-store-memory: "1000000000"
      template:
        metadata:
          labels:
            app.kubernetes.io/name: rode
            app.kubernetes.io/component: ray-head
        spec:
          securityContext:
            runAsUser: 1000
            runAsNonRoot: true
          containers:
            - name: ray-head
              image: rode:0.2.0
              imagePullPolicy: IfNotPresent
              env:
                - {name: RAY_USAGE_STATS_ENABLED, value: "0"}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8080, name: metrics}
              resources:
                requests: {cpu: "1", memory: 4Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts:
                - {name: checkpoints, mountPath: /checkpoints}
                - {name: shm, mountPath: /dev/shm}
          volumes:
            - name: checkpoints
              persistentVolumeClaim: {claimName: rode-checkpoints}
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 2Gi}
    workerGroupSpecs:
      - groupName: rollout
        replicas: 2
        minReplicas: 1
        maxReplicas: 8
        rayStartParams:
          metrics-export-port: "8080"
          object-store-memory: "1000000000"
        template:
          metadata:
            labels:
              app.kubernetes.io/name: rode
              app.kubernetes.io/component: ray-worker
          spec:
            securityContext:
              runAsUser: 1000
              runAsNonRoot: true
            containers:
              - name: ray-worker
                image: rode:0.2.0
                imagePullPolicy: IfNotPresent
                env:
                  - {name: RAY_USAGE_STATS_ENABLED, value: "0"}
                ports:
                  - {containerPort: 8080, name: metrics}
                resources:
                  requests: {cpu: "4", memory: 8Gi}
                  limits: {cpu: "4", memory: 8Gi}
                volumeMounts:
                  - {name: checkpoints, mountPath: /checkpoints}
                  - {name: shm, mountPath: /dev/shm}
            volumes:
              - name: checkpoints
                persistentVolumeClaim: {claimName: rode-checkpoints}
              - name: shm
                emptyDir: {medium: Memory, sizeLimit: 2Gi}
