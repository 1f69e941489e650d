# Fusion: https to every replica of its downstream services, with its own client certificate (mutual TLS) and
# its own bearer token (identity with the `stream` scope); at most 4 sessions per identity.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-fusion
spec:
  template:
    spec:
      containers:
        - name: fusion
          env:
            # With the client TLS files the resolved pods are reached over https, their
            # certificates verified against the Service name (capsule-preprocess, capsule-magloc).
            - {name: FUSION_PREPROCESS_ADDR, value: "dns:///capsule-preprocess:50051"}
            - {name: FUSION_MAGLOC_ADDR, value: "dns:///capsule-magloc:50051"}
            - {name: FUSION_DOWNSTREAM_CA, value: /etc/capsule/tls/ca.crt}
            - {name: FUSION_DOWNSTREAM_CERT, value: /etc/capsule/fusion-client/tls.crt}
            - {name: FUSION_DOWNSTREAM_KEY, value: /etc/capsule/fusion-client/tls.key}
            - {name: FUSION_DOWNSTREAM_TOKEN_FILE, value: /etc/capsule/downstream/token}
            - {name: FUSION_MAX_SESSIONS_PER_IDENTITY, value: "4"}
          volumeMounts:
            - {name: fusion-client-tls, mountPath: /etc/capsule/fusion-client, readOnly: true}
            - {name: downstream-token, mountPath: /etc/capsule/downstream, readOnly: true}
      volumes:
        - name: fusion-client-tls
          secret: {secretName: capsule-fusion-client-tls, defaultMode: 0440}
        - name: downstream-token
          secret: {secretName: capsule-fusion-downstream-token, defaultMode: 0440}
