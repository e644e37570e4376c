# palm-serve replicas for Kubernetes: a StatefulSet (stable names palm-0, palm-1, ... used as
# --replica-id, so episode ids and Envoy's clusters name the pod) behind a headless Service (one
# DNS name per pod: palm-0.palm). README "Scaling out".
#   kubectl apply -f docker/k8s/palm-serve.yaml -f docker/k8s/envoy.yaml
# Scaling to N replicas: set replicas here and regenerate the Envoy config (docker/k8s/envoy-config.yaml)
# with the palm-envoy command at its top, for palm-0 .. palm-(N-1).
# Secrets (README "Security" makes the files): palm-serve-secrets holds `tokens` (one a line),
# `tls.crt`/`tls.key` (a certificate for the names palm and *.palm) and `ca.crt` (its CA):
#   kubectl create secret generic palm-serve-secrets --from-file=tokens --from-file=tls.crt=server.pem \
#     --from-file=tls.key=server.key --from-file=ca.crt=ca.pem
# Envoy speaks TLS to the replicas and passes each client's token through. ZeroMQ is off here (it
# needs CURVE keys beyond loopback: add --zmq-port 5555 --curve-secret-key/--curve-clients-dir).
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
      securityContext: {runAsNonRoot: true, runAsUser: 1000, fsGroup: 1000}  # fsGroup: the secrets are readable
      containers:
        - name: palm-serve
          image: palm-serve:cpu
          args: ["--replica-id", "$(POD_NAME)", "--episode-ttl-s", "300", "--metrics-port", "9090", "--zmq-port", "0",
                 "--auth-token-file", "/secrets/tokens", "--tls-cert", "/secrets/tls.crt", "--tls-key", "/secrets/tls.key"]
          env:
            - name: POD_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          # ready = warmed up (grpc.health.v1 SERVING, asked over TLS: a kubelet gRPC probe cannot);
          # it stays ready while draining its open episodes
          readinessProbe:
            exec:
              command: ["python", "-m", "palm_client", "grpc://127.0.0.1:50051", "--health",
                        "--tls-ca", "/secrets/ca.crt", "--tls-server-name", "palm"]
            periodSeconds: 20
            timeoutSeconds: 10
          startupProbe:
            exec:
              command: ["python", "-m", "palm_client", "grpc://127.0.0.1:50051", "--health",
                        "--tls-ca", "/secrets/ca.crt", "--tls-server-name", "palm"]
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 30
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
          volumeMounts:
            - {name: secrets, mountPath: /secrets, readOnly: true}
      volumes:
        - name: secrets
          secret: {secretName: palm-serve-secrets, defaultMode: 0440}
