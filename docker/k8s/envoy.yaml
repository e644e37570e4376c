# Envoy as the single front of the palm-serve StatefulSet (docker/k8s/palm-serve.yaml): a Deployment
# and its Service. Its config (docker/k8s/envoy-config.yaml) is written by palm-envoy and mounted
# from the ConfigMap that kustomization.yaml makes; clients reach grpcs://palm-front:8080 with the
# certificate of the Secret palm-front-tls (kubectl create secret tls palm-front-tls --cert ... --key ...).
# Envoy holds no episode state: it may run more than one replica.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: palm-envoy
  labels: {app.kubernetes.io/name: palm-envoy}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: palm-envoy}
  template:
    metadata:
      labels: {app.kubernetes.io/name: palm-envoy}
    spec:
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.40-latest
          args: ["-c", "/etc/palm-envoy/config/envoy.yaml", "--concurrency", "2", "--log-level", "warning"]
          ports:
            - {name: grpc, containerPort: 8080}
          readinessProbe:
            tcpSocket: {port: grpc}
            periodSeconds: 5
          resources:
            requests: {cpu: 500m, memory: 128Mi}
            limits: {memory: 512Mi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
          volumeMounts:
            - {name: config, mountPath: /etc/palm-envoy/config, readOnly: true}
            - {name: tls, mountPath: /etc/palm-envoy/tls, readOnly: true}
            - {name: upstream, mountPath: /etc/palm-envoy/upstream, readOnly: true}
      volumes:
        - name: config
          configMap: {name: palm-envoy}
        - name: tls
          secret: {secretName: palm-front-tls}
        - name: upstream  # the CA of the replicas' certificates (Envoy speaks TLS to them)
          secret: {secretName: palm-serve-secrets, items: [{key: ca.crt, path: ca.crt}]}
---
apiVersion: v1
kind: Service
metadata:
  name: palm-front
  labels: {app.kubernetes.io/name: palm-envoy}
spec:
  selector: {app.kubernetes.io/name: palm-envoy}
  ports:
    - {name: grpc, port: 8080, targetPort: grpc}
