# palm-serve replicas for Kubernetes: a StatefulSet (stable names palm-0, palm-1, ... used as
# --replica-id, so episode ids and Envoy's clusters name the pod) behind a headless Service (one
# DNS name per pod: palm-0.palm). README "Scaling out".
#   kubectl apply -f docker/k8s/palm-serve.yaml -f docker/k8s/envoy.yaml
# Scaling to N replicas: set replicas here and regenerate the Envoy ConfigMap (docker/k8s/envoy.yaml)
# with palm-envoy for palm-0 .. palm-(N-1).
apiVersion: v1
kind: Service
metadata:
  name: palm
  labels: {app.kubernetes.io/name: palm-serve}
spec:
  clusterIP: None
  # a draining (or terminating) pod keeps its DNS name: Envoy must still reach its open episodes;
  # placement is decided by Envoy's health check on palm.v1.Placement, not by readiness
  publishNotReadyAddresses: true
  selector: {app.kubernetes.io/name: palm-serve}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: zmq, port: 5555, targetPort: zmq}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: palm
  labels: {app.kubernetes.io/name: palm-serve}
spec:
  serviceName: palm
  replicas: 2
  podManagementPolicy: Parallel
  selector:
    matchLabels: {app.kubernetes.io/name: palm-serve}
  template:
    metadata:
      labels: {app.kubernetes.io/name: palm-serve}
    spec:
      # a drain waits for the open episodes to end or expire (--episode-ttl-s 300) before exiting
      terminationGracePeriodSeconds: 330
      securityContext: {runAsNonRoot: true, runAsUser: 1000}
      containers:
        - name: palm-serve
          image: palm-serve:cpu
          # --insecure: plain gRPC inside the cluster behind Envoy's TLS; give the replicas tokens and TLS
          # (README "Security") where the pod network is not trusted
          args: ["--replica-id", "$(POD_NAME)", "--episode-ttl-s", "300", "--metrics-port", "9090", "--insecure"]
          env:
            - name: POD_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: zmq, containerPort: 5555}
            - {name: metrics, containerPort: 9090}
          # ready = warmed up (grpc.health.v1 SERVING); it stays ready while draining its open episodes
          readinessProbe:
            grpc: {port: 50051, service: palm.v1.PolicyService}
            periodSeconds: 5
            failureThreshold: 2
          startupProbe:
            grpc: {port: 50051}
            periodSeconds: 5
            failureThreshold: 60
          lifecycle:
            # drain before the SIGTERM: no new episodes here, the open ones are served until they end
            # or expire, then palm-serve (PID 1) exits 0 and this hook returns
            preStop:
              exec:
                command: ["/bin/sh", "-c", "kill -USR1 1; while kill -0 1 2>/dev/null; do sleep 1; done"]
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 4Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
