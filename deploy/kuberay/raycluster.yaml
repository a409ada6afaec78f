# A long-lived Ray cluster running the rode image; submit training to it with
#   kubectl port-forward svc/rode-head-svc 8265:8265
#   ray job submit --address http://127.0.0.1:8265 -- rode train --map 3m --steps 2000000 \
#     --ray-address auto --registry redis://redis:6379/0 --artifacts /checkpoints \
#     --clustering rode-clustering:50051
# Needs the KubeRay operator (>= 1.1), a Redis reachable as `redis`, the clustering Deployment
# (clustering.yaml) and a ReadWriteMany PVC `rode-checkpoints` for checkpoint blobs.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: rode
  labels:
    app.kubernetes.io/name: rode
spec:
  rayVersion: "2.60.0"
  headGroupSpec:
    serviceType: ClusterIP
    rayStartParams:
      dashboard-host: "0.0.0.0"
      metrics-export-port: "8080"
      num-cpus: "1"  # keep the head light: the learner and actors go to workers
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
            image: rode:0.2.0  # built from deploy/docker/Dockerfile; push it and put your registry path here
            imagePullPolicy: IfNotPresent
            env:
              - name: RAY_USAGE_STATS_ENABLED
                value: "0"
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
          - name: shm  # the object store lives here; the default 64 MiB is too small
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
                - name: RAY_USAGE_STATS_ENABLED
                  value: "0"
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
