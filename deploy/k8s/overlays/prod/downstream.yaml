# Preprocess and magloc accept only clients with a certificate from the CA (mutual TLS): fusion.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-preprocess
spec:
  template:
    spec:
      containers:
        - name: preprocess
          env:
            - {name: CAPSULE_TLS_CLIENT_CA, value: /etc/capsule/tls/ca.crt}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: capsule-magloc
spec:
  template:
    spec:
      containers:
        - name: magloc
          env:
            - {name: CAPSULE_TLS_CLIENT_CA, value: /etc/capsule/tls/ca.crt}
