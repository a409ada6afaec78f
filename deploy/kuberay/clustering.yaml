# The role clustering gRPC service for the Ray clusters above: a Deployment and a Service named
# rode-clustering (gRPC 50051, Prometheus metrics 9102). Kubernetes probes use grpc.health.v1,
# which the server answers without a token.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rode-clustering
  labels:
    app.kubernetes.io/name: rode
    app.kubernetes.io/component: clustering
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rode
      app.kubernetes.io/component: clustering
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rode
        app.kubernetes.io/component: clustering
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
    spec:
      securityContext:
        runAsUser: 1000
        runAsNonRoot: true
      terminationGracePeriodSeconds: 15  # the server drains in-flight fits for --grace 5 s
      containers:
        - name: clustering
          image: rode:0.2.0
          imagePullPolicy: IfNotPresent
          args: ["serve-clustering", "--host", "0.0.0.0", "--port", "50051", "--metrics-port", "9102", "--workers", "2"]
          ports:
            - {containerPort: 50051, name: grpc}
            - {containerPort: 9102, name: metrics}
          readinessProbe:
            grpc: {port: 50051, service: rode.clustering.v1.RoleClustering}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: rode-clustering
  labels:
    app.kubernetes.io/name: rode
    app.kubernetes.io/component: clustering
spec:
  selector:
    app.kubernetes.io/name: rode
    app.kubernetes.io/component: clustering
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9102, targetPort: metrics}
