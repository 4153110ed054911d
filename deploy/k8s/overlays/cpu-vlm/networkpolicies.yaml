# The model server's traffic: the vlm service reaches it on 8000; it reaches nothing
# (default-deny-all and allow-dns of the base cover the rest).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: model-server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: model-server
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: vlm
      ports:
        - protocol: TCP
          port: 8000
  egress: []
---
# the vlm service's way to the model server (next to its way to Redis, in the base)
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: vlm-to-model-server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: vlm
  policyTypes: ["Egress"]
  egress:
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: model-server
      ports:
        - protocol: TCP
          port: 8000
