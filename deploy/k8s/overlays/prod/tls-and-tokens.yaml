# JSON patch for every Deployment (its one container is index 0).
- op: add
  path: /spec/template/spec/containers/0/env/-
  value: {name: CAPSULE_TLS_CERT, value: /etc/capsule/tls/tls.crt}
- op: add
  path: /spec/template/spec/containers/0/env/-
  value: {name: CAPSULE_TLS_KEY, value: /etc/capsule/tls/tls.key}
- op: add
  path: /spec/template/spec/containers/0/env/-
  value: {name: CAPSULE_AUTH_TOKENS, value: /etc/capsule/auth/tokens}
- op: add
  path: /spec/template/spec/containers/0/volumeMounts/-
  value: {name: tls, mountPath: /etc/capsule/tls, readOnly: true}
- op: add
  path: /spec/template/spec/containers/0/volumeMounts/-
  value: {name: auth-tokens, mountPath: /etc/capsule/auth, readOnly: true}
# Owned by root, group 10001 (the pods' fsGroup), readable by the group only.
- op: add
  path: /spec/template/spec/volumes/-
  value:
    name: tls
    secret: {secretName: capsule-tls, defaultMode: 0440}
- op: add
  path: /spec/template/spec/volumes/-
  value:
    name: auth-tokens
    secret: {secretName: capsule-auth-tokens, defaultMode: 0440}
