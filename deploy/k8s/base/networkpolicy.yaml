# Who may talk to whom, inside the namespace the overlay picks. NetworkPolicies are additive:
# the first denies everything, each next one opens one path.
#
#   from anywhere (inside or outside the cluster) -> fusion        :50051
#   fusion                                        -> preprocess    :50051
#   fusion                                        -> magloc        :50051
#   pods of this namespace                        -> trainer       :50051
#   the metrics namespace (label below)           -> every pod     :9090  (Prometheus)
#   every pod                                     -> cluster DNS   :53
#
# Enforced only by a network plugin that implements NetworkPolicy (Calico, Cilium, ...).
# The kubelet's probes come from the node, which most plugins admit whatever the policies.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-default-deny
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector: {}
  policyTypes: [Ingress, Egress]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-dns
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector: {}
  policyTypes: [Egress]
  egress:
    - to:
        - namespaceSelector:
            matchLabels: {kubernetes.io/metadata.name: kube-system}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
---
# Fusion is the only service reachable from outside the namespace, on its gRPC port only.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-fusion-ingress
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: capsule-fusion}
  policyTypes: [Ingress]
  ingress:
    - ports:
        - {protocol: TCP, port: 50051}
---
# Fusion's only outgoing connections: preprocess and magloc (and DNS, above).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-fusion-egress
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: capsule-fusion}
  policyTypes: [Egress]
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: capsule-preprocess}
        - podSelector:
            matchLabels: {app.kubernetes.io/name: capsule-magloc}
      ports:
        - {protocol: TCP, port: 50051}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-preprocess-ingress
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: capsule-preprocess}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: capsule-fusion}
      ports:
        - {protocol: TCP, port: 50051}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-magloc-ingress
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: capsule-magloc}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: capsule-fusion}
      ports:
        - {protocol: TCP, port: 50051}
---
# The trainer takes datasets and publishes models: only from pods of this namespace (a job or
# an operator's pod started there; `kubectl port-forward` reaches it through the kubelet).
# Fusion's egress policy keeps fusion itself away from it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-trainer-ingress
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: capsule-trainer}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector: {}
      ports:
        - {protocol: TCP, port: 50051}
---
# Prometheus scrapes /metrics (plaintext, no authentication: it carries no patient data, only
# counts and latencies) from the namespace labelled here; the fusion autoscaler's custom metric
# comes from it. Overlays change the namespace name if theirs differs.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: capsule-metrics-ingress
  labels: {app.kubernetes.io/part-of: capsule}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/part-of: capsule}
  policyTypes: [Ingress]
  ingress:
    - from:
        - namespaceSelector:
            matchLabels: {kubernetes.io/metadata.name: monitoring}
      ports:
        - {protocol: TCP, port: 9090}
