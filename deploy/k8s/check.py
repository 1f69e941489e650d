"""Offline checks of the Kubernetes manifests in deploy/k8s (run by check.sh).

1. Schemas: every resource of the base's files, and of the base and each overlay as kustomize
   renders them, against the Kubernetes API's JSON schemas (kubernetes-validate, strict: unknown
   fields are errors) of the oldest and newest versions named below.
2. References: patches name resources that exist (kustomize skips a patch whose target
   matches nothing, without a word), and JSON patches' paths exist in them; Services, PodDisruptionBudgets, autoscalers
   and NetworkPolicies select or target workloads that exist.
3. The deployment's rules (deploy/README.md): security context, requests and limits, probes,
   who may reach whom, TLS and tokens in prod, environment variables the binary reads, the
   autoscaled metric the fusion service exports.

Usage: check.py --root REPO [--render CMD] ; exits 1 on any failure.
"""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import sys
from pathlib import Path

import yaml

import kubernetes_validate

# Native gRPC probes are GA from 1.27; the newest schema this kubernetes-validate ships.
VERSIONS = ["1.27.0", "1.37.0"]
UID = 10001
GRPC_PORT = 50051
METRICS_PORT = 9090
OVERLAYS = ["dev", "prod"]
APP = "app.kubernetes.io/name"
SERVICES = ["capsule-preprocess", "capsule-magloc", "capsule-fusion", "capsule-trainer"]
# Services with more than one replica, which get a PodDisruptionBudget.
WITH_PDB = ["capsule-preprocess", "capsule-magloc", "capsule-fusion"]
# Readiness asks each server for its own gRPC service (dev, where the probes are native gRPC).
HEALTH_NAMES = {
    "capsule-preprocess": "capsule.v1.Preprocess",
    "capsule-magloc": "capsule.v1.MagneticLocalizer",
    "capsule-fusion": "capsule.v1.Fusion",
    "capsule-trainer": "capsule.v1.Trainer",
}
PROD_SECRETS = {"capsule-tls", "capsule-fusion-client-tls", "capsule-auth-tokens", "capsule-fusion-downstream-token"}
# Environment variables the image or the platform reads, not a clap option of the binary.
ENV_NOT_IN_CLAP = {"RUST_LOG"}


class Report:
    def __init__(self) -> None:
        self.failures: list[str] = []
        self.passed = 0

    def check(self, ok: bool, what: str) -> bool:
        if ok:
            self.passed += 1
        else:
            self.failures.append(what)
            print(f"  FAIL {what}")
        return ok


def load_docs(text: str, origin: str) -> list[dict]:
    docs = [d for d in yaml.safe_load_all(text) if d is not None]
    for d in docs:
        if not isinstance(d, dict) or "kind" not in d or "apiVersion" not in d:
            raise SystemExit(f"{origin}: a document without kind/apiVersion")
    return docs


def ident(doc: dict) -> str:
    return f"{doc['kind']}/{doc['metadata'].get('name', '?')}"


def validate_schemas(report: Report, docs: list[dict], origin: str) -> None:
    for doc in docs:
        for version in VERSIONS:
            try:
                kubernetes_validate.validate(doc, version, strict=True)
                report.check(True, "")
            except kubernetes_validate.ValidationError as e:
                path = "/".join(str(p) for p in e.path)
                report.check(False, f"{origin}: {ident(doc)} invalid for Kubernetes {version} at {path}: {e.message}")
            except kubernetes_validate.SchemaNotFoundError as e:
                report.check(False, f"{origin}: {ident(doc)}: {e.message}")


def by_kind(docs: list[dict], kind: str) -> dict[str, dict]:
    return {d["metadata"]["name"]: d for d in docs if d["kind"] == kind}


def matches(selector: dict, labels: dict) -> bool:
    """A label selector (matchLabels only, which is all these manifests use) against labels."""
    if set(selector) - {"matchLabels"}:
        return False
    return all(labels.get(k) == v for k, v in selector.get("matchLabels", {}).items())


def pod_labels(dep: dict) -> dict:
    return dep["spec"]["template"]["metadata"].get("labels", {})


def clap_env_names(root: Path) -> set[str]:
    names: set[str] = set()
    for base in ("crates", "services"):
        for path in (root / base).rglob("*.rs"):
            names.update(re.findall(r'env\s*=\s*"([A-Z][A-Z0-9_]*)"', path.read_text(encoding="utf-8")))
    return names


def exported_fusion_gauge(root: Path, name: str) -> bool:
    """Whether services/fusion registers `name` (its registry's prefix `fusion` + `_` + the name)."""
    lib = (root / "services/fusion/src/lib.rs").read_text(encoding="utf-8")
    metrics = (root / "services/fusion/src/metrics.rs").read_text(encoding="utf-8")
    prefix = re.search(r'Registry::new\("([a-z_]+)"\)', lib)
    if not prefix or not name.startswith(prefix.group(1) + "_"):
        return False
    short = name[len(prefix.group(1)) + 1 :]
    return re.search(r'\.gauge\(\s*"' + re.escape(short) + '"', metrics) is not None


def check_workloads(report: Report, docs: list[dict], env: str, root: Path) -> None:
    deps = by_kind(docs, "Deployment")
    report.check(sorted(deps) == sorted(SERVICES), f"{env}: Deployments are {sorted(SERVICES)} (found {sorted(deps)})")
    known_env = clap_env_names(root) | ENV_NOT_IN_CLAP
    for name, dep in deps.items():
        where = f"{env}: Deployment/{name}"
        pod = dep["spec"]["template"]["spec"]
        psc = pod.get("securityContext", {})
        report.check(psc.get("runAsNonRoot") is True, f"{where}: pod runAsNonRoot")
        report.check(psc.get("runAsUser") == UID and psc.get("runAsGroup") == UID, f"{where}: pod uid/gid {UID}")
        report.check(psc.get("seccompProfile", {}).get("type") == "RuntimeDefault", f"{where}: pod seccomp RuntimeDefault")
        report.check(pod.get("automountServiceAccountToken") is False, f"{where}: no service account token")
        report.check(matches(dep["spec"]["selector"], pod_labels(dep)), f"{where}: selector matches its pods")
        containers = pod["containers"]
        report.check(len(containers) == 1 and not pod.get("initContainers"), f"{where}: one container")
        volumes = {v["name"]: v for v in pod.get("volumes", [])}
        for c in containers:
            cw = f"{where}/{c['name']}"
            sc = c.get("securityContext", {})
            report.check(sc.get("readOnlyRootFilesystem") is True, f"{cw}: readOnlyRootFilesystem")
            report.check(sc.get("allowPrivilegeEscalation") is False, f"{cw}: allowPrivilegeEscalation false")
            report.check(sc.get("privileged") in (None, False), f"{cw}: not privileged")
            report.check(sc.get("capabilities", {}).get("drop") == ["ALL"] and not sc.get("capabilities", {}).get("add"),
                         f"{cw}: capabilities drop ALL, add none")
            report.check(sc.get("runAsNonRoot") is True and sc.get("runAsUser", UID) == UID, f"{cw}: non-root uid {UID}")
            report.check(sc.get("seccompProfile", {}).get("type", "RuntimeDefault") == "RuntimeDefault",
                         f"{cw}: seccomp RuntimeDefault")
            res = c.get("resources", {})
            for part in ("requests", "limits"):
                report.check({"cpu", "memory"} <= set(res.get(part, {})), f"{cw}: {part} for cpu and memory")
            ports = {p["containerPort"] for p in c.get("ports", [])}
            report.check({GRPC_PORT, METRICS_PORT} <= ports, f"{cw}: ports {GRPC_PORT} and {METRICS_PORT}")
            for probe_name in ("readinessProbe", "livenessProbe"):
                probe = c.get(probe_name)
                if not report.check(isinstance(probe, dict), f"{cw}: {probe_name}"):
                    continue
                handlers = [h for h in ("grpc", "httpGet", "tcpSocket", "exec") if h in probe]
                report.check(len(handlers) == 1, f"{cw}: {probe_name} has one handler ({handlers})")
                if env == "dev" or env == "base":
                    grpc = probe.get("grpc", {})
                    report.check(grpc.get("port") == GRPC_PORT, f"{cw}: {probe_name} is a gRPC health probe on {GRPC_PORT}")
                    if probe_name == "readinessProbe":
                        report.check(grpc.get("service") == HEALTH_NAMES[name],
                                     f"{cw}: readiness asks for {HEALTH_NAMES[name]}")
            envs = {e["name"]: e.get("value") for e in c.get("env", [])}
            report.check(len(envs) == len(c.get("env", [])), f"{cw}: no variable set twice")
            for e in envs:
                report.check(e in known_env, f"{cw}: {e} is read by the binary (an `env = \"{e}\"` in crates/ or services/)")
            report.check(envs.get("CAPSULE_GRPC_ADDR") == f"0.0.0.0:{GRPC_PORT}", f"{cw}: gRPC on 0.0.0.0:{GRPC_PORT}")
            report.check(envs.get("CAPSULE_METRICS_ADDR") == f"0.0.0.0:{METRICS_PORT}", f"{cw}: metrics on :{METRICS_PORT}")
            mounts = c.get("volumeMounts", [])
            for m in mounts:
                report.check(m["name"] in volumes, f"{cw}: mount {m['mountPath']} has a volume")
            report.check(any(m["mountPath"] == "/tmp" for m in mounts), f"{cw}: a writable /tmp")
            # Every file a variable names lies on a mounted volume (the root filesystem is
            # read-only, and /models is in the image).
            for e, v in envs.items():
                if isinstance(v, str) and v.startswith("/") and not v.startswith("/models"):
                    report.check(any(v == m["mountPath"] or v.startswith(m["mountPath"].rstrip("/") + "/") for m in mounts),
                                 f"{cw}: {e}={v} lies on a mounted volume")
            if env == "dev":
                report.check(envs.get("CAPSULE_INSECURE") == "true", f"{cw}: dev serves plaintext (CAPSULE_INSECURE)")
            if env == "prod":
                report.check("CAPSULE_INSECURE" not in envs, f"{cw}: prod never sets CAPSULE_INSECURE")
                report.check(bool(envs.get("CAPSULE_TLS_CERT")) and bool(envs.get("CAPSULE_TLS_KEY")), f"{cw}: prod serves TLS")
                report.check(bool(envs.get("CAPSULE_AUTH_TOKENS")), f"{cw}: prod requires bearer tokens")
                if name in ("capsule-preprocess", "capsule-magloc"):
                    report.check(bool(envs.get("CAPSULE_TLS_CLIENT_CA")), f"{cw}: prod requires fusion's client certificate")
                if name == "capsule-fusion":
                    # dns:/// names are reached over https when the client TLS files are set
                    # (checked below); URLs must say https themselves.
                    for var in ("FUSION_PREPROCESS_ADDR", "FUSION_MAGLOC_ADDR"):
                        targets = [t.strip() for t in str(envs.get(var, "")).split(",") if t.strip()]
                        report.check(bool(targets) and all(t.startswith(("https://", "dns:")) for t in targets),
                                     f"{cw}: {var} is https (or dns:/// with client TLS)")
                    for var in ("FUSION_DOWNSTREAM_CA", "FUSION_DOWNSTREAM_CERT", "FUSION_DOWNSTREAM_KEY",
                                "FUSION_DOWNSTREAM_TOKEN_FILE"):
                        report.check(bool(envs.get(var)), f"{cw}: {var} set")
        if env == "prod":
            for v in volumes.values():
                if "secret" in v:
                    report.check(v["secret"]["secretName"] in PROD_SECRETS,
                                 f"{where}: secret {v['secret']['secretName']} is one deploy/README.md documents")
                    report.check(v["secret"].get("defaultMode", 0o644) & 0o007 == 0, f"{where}: secret {v['name']} not world-readable")


def check_references(report: Report, docs: list[dict], env: str) -> None:
    deps = by_kind(docs, "Deployment")
    services = by_kind(docs, "Service")
    for name in SERVICES:
        svc = services.get(name)
        if not report.check(svc is not None, f"{env}: Service/{name} exists"):
            continue
        dep = deps.get(name)
        report.check(dep is not None and all(pod_labels(dep).get(k) == v for k, v in svc["spec"]["selector"].items()),
                     f"{env}: Service/{name} selects Deployment/{name}'s pods")
        ports = {p["port"]: p for p in svc["spec"]["ports"]}
        report.check(GRPC_PORT in ports, f"{env}: Service/{name} port {GRPC_PORT}")
        if name in ("capsule-preprocess", "capsule-magloc"):
            # Fusion spreads its sessions over the pods behind the name (a ClusterIP would
            # balance connections, not streams).
            report.check(svc["spec"].get("clusterIP") == "None", f"{env}: Service/{name} is headless")
    fusion = deps.get("capsule-fusion")
    if fusion is not None:
        pod = fusion["spec"]["template"]["spec"]
        volumes = {v["name"]: v for v in pod.get("volumes", [])}
        claims = by_kind(docs, "PersistentVolumeClaim")
        for c in pod.get("containers", []):
            envs = {e["name"]: e.get("value") for e in c.get("env", [])}
            # Sessions resume on any replica (issue 20 item 4) only if every replica sees the
            # snapshots: FUSION_RESUME_DIR on a ReadWriteMany claim defined here.
            resume = envs.get("FUSION_RESUME_DIR")
            if report.check(isinstance(resume, str) and resume.startswith("/"), f"{env}: fusion sets FUSION_RESUME_DIR"):
                mount = next((m for m in c.get("volumeMounts", []) if m["mountPath"].rstrip("/") == resume.rstrip("/")), None)
                volume = (volumes.get(mount["name"]) or {}) if mount else {}
                claim = (volume.get("persistentVolumeClaim") or {}).get("claimName")
                pvc = claims.get(claim) if claim else None
                if env == "dev":
                    # Development clusters seldom have an RWX class: an emptyDir is allowed there.
                    report.check("emptyDir" in volume or (pvc is not None and "ReadWriteMany" in pvc["spec"].get("accessModes", [])),
                                 f"{env}: fusion's FUSION_RESUME_DIR is an emptyDir or a ReadWriteMany claim")
                else:
                    report.check(pvc is not None and "ReadWriteMany" in pvc["spec"].get("accessModes", []),
                                 f"{env}: fusion's FUSION_RESUME_DIR is a ReadWriteMany PersistentVolumeClaim shared by its replicas")
            for var, name in (("FUSION_PREPROCESS_ADDR", "capsule-preprocess"), ("FUSION_MAGLOC_ADDR", "capsule-magloc")):
                report.check(str(envs.get(var)) == f"dns:///{name}:{GRPC_PORT}",
                             f"{env}: fusion's {var} resolves the headless Service/{name}")
    pdbs = by_kind(docs, "PodDisruptionBudget")
    for name in WITH_PDB:
        pdb = pdbs.get(name)
        report.check(pdb is not None and name in deps and matches(pdb["spec"]["selector"], pod_labels(deps[name])),
                     f"{env}: PodDisruptionBudget/{name} selects Deployment/{name}")
    for pdb_name, pdb in pdbs.items():
        report.check(any(matches(pdb["spec"]["selector"], pod_labels(d)) for d in deps.values()),
                     f"{env}: PodDisruptionBudget/{pdb_name} selects some pods")
    hpas = by_kind(docs, "HorizontalPodAutoscaler")
    for hpa_name, hpa in hpas.items():
        ref = hpa["spec"]["scaleTargetRef"]
        target = deps.get(ref["name"])
        report.check(ref["kind"] == "Deployment" and target is not None, f"{env}: HPA/{hpa_name} targets an existing Deployment")
        if target is not None:
            report.check("replicas" not in target["spec"], f"{env}: Deployment/{ref['name']} leaves replicas to its HPA")
        report.check(hpa["spec"].get("minReplicas", 1) <= hpa["spec"]["maxReplicas"], f"{env}: HPA/{hpa_name} min <= max")
    for pol_name, pol in by_kind(docs, "NetworkPolicy").items():
        sel = pol["spec"]["podSelector"]
        report.check(sel == {} or any(matches(sel, pod_labels(d)) for d in deps.values()),
                     f"{env}: NetworkPolicy/{pol_name} selects some pods")


def check_hpas(report: Report, docs: list[dict], env: str, root: Path) -> None:
    hpas = by_kind(docs, "HorizontalPodAutoscaler")
    pre = hpas.get("capsule-preprocess", {}).get("spec", {})
    report.check(any(m.get("type") == "Resource" and m["resource"]["name"] == "cpu" for m in pre.get("metrics", [])),
                 f"{env}: preprocess autoscales on CPU")
    fus = hpas.get("capsule-fusion", {}).get("spec", {})
    pods_metrics = [m["pods"]["metric"]["name"] for m in fus.get("metrics", []) if m.get("type") == "Pods"]
    report.check(len(pods_metrics) == 1, f"{env}: fusion autoscales on one per-pod metric")
    for metric in pods_metrics:
        report.check(exported_fusion_gauge(root, metric),
                     f"{env}: fusion's autoscaler metric {metric} is a gauge services/fusion exports")


def peers_external(rule: dict) -> bool:
    """Whether an ingress rule admits sources outside the namespace."""
    if not rule.get("from"):
        return True
    return any("namespaceSelector" in p or "ipBlock" in p for p in rule["from"])


def rule_ports(rule: dict) -> set:
    return {p.get("port") for p in rule.get("ports", [])} or {"any"}


def check_network(report: Report, docs: list[dict], env: str) -> None:
    pols = list(by_kind(docs, "NetworkPolicy").values())
    deps = by_kind(docs, "Deployment")
    report.check(any(p["spec"]["podSelector"] == {} and set(p["spec"].get("policyTypes", [])) == {"Ingress", "Egress"}
                     and not p["spec"].get("ingress") and not p["spec"].get("egress") for p in pols),
                 f"{env}: a default-deny policy for ingress and egress")

    def applies(pol: dict, name: str) -> bool:
        return name in deps and (pol["spec"]["podSelector"] == {} or matches(pol["spec"]["podSelector"], pod_labels(deps[name])))

    for name in SERVICES:
        external = set()
        internal_from = []
        for pol in pols:
            if not applies(pol, name):
                continue
            for rule in pol["spec"].get("ingress", []):
                if peers_external(rule):
                    ok_metrics = rule_ports(rule) == {METRICS_PORT} and all(
                        "namespaceSelector" in p and "ipBlock" not in p for p in rule.get("from", [{}])
                    ) and bool(rule.get("from"))
                    if not ok_metrics:
                        external |= rule_ports(rule)
                else:
                    internal_from.append(rule)
        if name == "capsule-fusion":
            report.check(external == {GRPC_PORT}, f"{env}: fusion reachable from outside on {GRPC_PORT} only ({external})")
        else:
            report.check(not external, f"{env}: {name} not reachable from outside the namespace (metrics aside)")
        if name in ("capsule-preprocess", "capsule-magloc"):
            sources = [p.get("podSelector", {}) for r in internal_from for p in r.get("from", [])]
            report.check(bool(sources) and all(s == {"matchLabels": {APP: "capsule-fusion"}} for s in sources),
                         f"{env}: {name} reachable from fusion only")
    # Fusion's egress: preprocess and magloc on the gRPC port, and DNS.
    egress_to = []
    for pol in pols:
        if applies(pol, "capsule-fusion"):
            for rule in pol["spec"].get("egress", []):
                dns = rule_ports(rule) == {53}
                for peer in rule.get("to", [{}]):
                    if not dns:
                        egress_to.append((peer.get("podSelector", {}).get("matchLabels", {}).get(APP), frozenset(rule_ports(rule)),
                                          "namespaceSelector" in peer or "ipBlock" in peer))
    report.check(sorted(egress_to) == sorted([("capsule-preprocess", frozenset({GRPC_PORT}), False),
                                             ("capsule-magloc", frozenset({GRPC_PORT}), False)]),
                 f"{env}: fusion's egress goes to preprocess and magloc :{GRPC_PORT} only ({egress_to})")


def check_namespace(report: Report, docs: list[dict], env: str) -> None:
    namespaces = by_kind(docs, "Namespace")
    report.check(len(namespaces) == 1, f"{env}: one Namespace")
    for ns_name, ns in namespaces.items():
        labels = ns["metadata"].get("labels", {})
        report.check(labels.get("pod-security.kubernetes.io/enforce") == "restricted",
                     f"{env}: Namespace/{ns_name} enforces the restricted Pod Security Standard")
        for d in docs:
            if d["kind"] != "Namespace":
                report.check(d["metadata"].get("namespace") == ns_name, f"{env}: {ident(d)} in namespace {ns_name}")


# ---- without a kustomize renderer: the files themselves, and where the patches point ---------

def json_pointer_ok(doc, path: str, op: str) -> bool:
    parts = [p.replace("~1", "/").replace("~0", "~") for p in path.lstrip("/").split("/")]
    node = doc
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            if part == "-" and last and op == "add":
                return True
            if not part.isdigit() or int(part) >= len(node) + (1 if last and op == "add" else 0):
                return False
            if last:
                return True
            node = node[int(part)]
        elif isinstance(node, dict):
            if last:
                return op == "add" or part in node
            if part not in node:
                return False
            node = node[part]
        else:
            return False
    return True


def target_matches(target: dict, doc: dict) -> bool:
    if "kind" in target and target["kind"] != doc["kind"]:
        return False
    if "name" in target and target["name"] != doc["metadata"]["name"]:
        return False
    for term in filter(None, target.get("labelSelector", "").split(",")):
        k, _, v = term.partition("=")
        if doc["metadata"].get("labels", {}).get(k.strip()) != v.strip():
            return False
    return True


def check_overlay_statically(report: Report, overlay: Path, base_docs: list[dict]) -> None:
    env = overlay.name
    kust = yaml.safe_load((overlay / "kustomization.yaml").read_text())
    own = []
    for res in kust.get("resources", []):
        path = (overlay / res).resolve()
        if path.is_dir():
            report.check((path / "kustomization.yaml").exists(), f"{env}: resource {res} is a kustomization")
        else:
            docs = load_docs(path.read_text(), str(path))
            own += docs
            validate_schemas(report, docs, f"{env}/{res}")
    pool = base_docs + own
    for i, patch in enumerate(kust.get("patches", [])):
        text = patch.get("patch") or (overlay / patch["path"]).read_text()
        body = yaml.safe_load_all(text)
        body = [b for b in body if b is not None]
        if "target" in patch:
            hits = [d for d in pool if target_matches(patch["target"], d)]
            report.check(bool(hits), f"{env}: patch {i} ({patch['target']}) targets existing resources")
            ops = body[0] if len(body) == 1 and isinstance(body[0], list) else None
            if ops is not None:
                for d in hits:
                    for op in ops:
                        report.check(json_pointer_ok(d, op["path"], op["op"]),
                                     f"{env}: patch {i} {op['op']} {op['path']} applies to {ident(d)}")
        else:
            for b in body:
                hit = [d for d in pool if d["kind"] == b["kind"] and d["metadata"]["name"] == b["metadata"]["name"]]
                report.check(bool(hit), f"{env}: patch {patch.get('path', i)} names an existing {ident(b)}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--render", help="command that renders a kustomization directory (its path appended)")
    args = ap.parse_args()
    root = args.root.resolve()
    k8s = root / "deploy/k8s"
    report = Report()

    print(f"schemas: Kubernetes {', '.join(VERSIONS)} (kubernetes-validate {kubernetes_validate.version.__version__}, strict)")
    base_kust = yaml.safe_load((k8s / "base/kustomization.yaml").read_text())
    base_docs = []
    for res in base_kust["resources"]:
        docs = load_docs((k8s / "base" / res).read_text(), f"base/{res}")
        validate_schemas(report, docs, f"base/{res}")
        base_docs += docs
    print(f"  base files: {len(base_docs)} resources in {len(base_kust['resources'])} files")

    if args.render:
        for env in ["base"] + OVERLAYS:
            d = k8s / "base" if env == "base" else k8s / "overlays" / env
            cmd = shlex.split(args.render) + [str(d)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if not report.check(out.returncode == 0, f"{env}: `{' '.join(cmd)}` renders ({out.stderr.strip()[:500]})"):
                continue
            docs = load_docs(out.stdout, f"{env} (rendered)")
            validate_schemas(report, docs, f"{env} (rendered)")
            check_references(report, docs, env)
            check_workloads(report, docs, env, root)
            check_hpas(report, docs, env, root)
            check_network(report, docs, env)
            if env != "base":
                check_namespace(report, docs, env)
            kinds = {}
            for doc in docs:
                kinds[doc["kind"]] = kinds.get(doc["kind"], 0) + 1
            print(f"  {env} rendered: {len(docs)} resources ({', '.join(f'{v} {k}' for k, v in sorted(kinds.items()))})")
    else:
        print("  WARNING: no kustomize renderer (kubectl kustomize or kustomize): overlays checked as files only")
        check_references(report, base_docs, "base")
        check_workloads(report, base_docs, "base", root)
        check_hpas(report, base_docs, "base", root)
        check_network(report, base_docs, "base")
    # Also with a renderer: kustomize applies a patch whose target matches nothing silently.
    for env in OVERLAYS:
        check_overlay_statically(report, k8s / "overlays" / env, base_docs)

    dockerfile = (root / "deploy/Dockerfile").read_text()
    report.check(re.search(rf"^USER {UID}:{UID}$", dockerfile, re.M) is not None, f"deploy/Dockerfile runs as {UID}:{UID}")

    print(f"{report.passed} passed, {len(report.failures)} failed")
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())
