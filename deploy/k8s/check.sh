#!/usr/bin/env bash
# Offline check of the Kubernetes manifests: the base's files and the base and each overlay as
# kustomize renders them, against the Kubernetes API's schemas (kubernetes-validate, strict),
# then the references between resources and the deployment's rules (check.py says which).
# Exits non-zero on any failure. Needs python3 and, for rendering, `kubectl kustomize` or
# `kustomize build` (without either, the overlays are checked as files: patch targets only).
# Installs kubernetes-validate and PyYAML from PyPI into a virtualenv the first time (set
# CAPSULE_DEPLOY_VENV to choose where); offline after that.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
start=$(date +%s)

py=python3
if ! "$py" -c 'import kubernetes_validate, yaml' 2>/dev/null; then
    venv=${CAPSULE_DEPLOY_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/capsule-deploy-venv}
    if ! "$venv/bin/python" -c 'import kubernetes_validate, yaml' 2>/dev/null; then
        echo "k8s check: installing kubernetes-validate and PyYAML into $venv"
        python3 -m venv "$venv"
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check 'kubernetes-validate==1.37.0' 'PyYAML>=6'
    fi
    py=$venv/bin/python
fi

render=()
if command -v kubectl >/dev/null 2>&1 && kubectl kustomize --help >/dev/null 2>&1; then
    render=(--render "kubectl kustomize")
    echo "k8s check: rendering with kubectl kustomize ($(kubectl version --client 2>/dev/null | tr '\n' ' '))"
elif command -v kustomize >/dev/null 2>&1; then
    render=(--render "kustomize build")
    echo "k8s check: rendering with kustomize build ($(kustomize version 2>/dev/null))"
fi

status=0
"$py" "$here/check.py" --root "$root" "${render[@]}" || status=$?
echo "k8s check: $( [ $status = 0 ] && echo ok || echo FAILED ) in $(( $(date +%s) - start )) s"
exit $status
