# kubectl apply -k docker/k8s     (README "Scaling out")
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - palm-serve.yaml
  - envoy.yaml
configMapGenerator:
  - name: palm-envoy
    files:
      - envoy.yaml=envoy-config.yaml
