"""Helpers of deploy/smoke.sh.

  smoke.py docker-args --rendered FILE --deployment NAME --ports FILE --secrets DIR
      The `docker run` arguments that run NAME's container the way the rendered overlay's pod
      spec says (environment, user, read-only root, capabilities, no privilege escalation,
      CPU and memory limits, volumes), with every address moved to a loopback port from the
      ports file (`name grpc metrics` per line) and each Secret volume taken from
      DIR/<secretName>/. One argument per line, for `mapfile`.

  smoke.py probes --rendered FILE --deployment NAME
      The readiness and liveness probes of NAME's container, one per line:
      `readiness grpc SERVICE`, `liveness tcp PORT`, `readiness http PORT PATH`.

  smoke.py health --addr HOST:PORT [--service NAME] [--ca PEM [--cert PEM --key PEM]]
      [--wait SECONDS]
      grpc.health.v1.Health/Check; prints the status, exits 0 on SERVING (waits for it up to
      --wait seconds).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import yaml

ADDRESS_VARS = {"CAPSULE_GRPC_ADDR": "grpc", "CAPSULE_METRICS_ADDR": "metrics"}
DOWNSTREAM_VARS = {"FUSION_PREPROCESS_ADDR": "capsule-preprocess", "FUSION_MAGLOC_ADDR": "capsule-magloc"}
CONTAINER_PORTS = {50051: "grpc", 9090: "metrics"}


def deployment(rendered: Path, name: str) -> dict:
    for doc in yaml.safe_load_all(rendered.read_text()):
        if doc and doc.get("kind") == "Deployment" and doc["metadata"]["name"] == name:
            return doc
    raise SystemExit(f"smoke.py: no Deployment {name} in {rendered}")


def read_ports(path: Path) -> dict[str, dict[str, int]]:
    ports = {}
    for line in path.read_text().splitlines():
        if line.strip():
            name, grpc, metrics = line.split()
            ports[name] = {"grpc": int(grpc), "metrics": int(metrics)}
    return ports


def docker_args(args: argparse.Namespace) -> int:
    dep = deployment(args.rendered, args.deployment)
    ports = read_ports(args.ports)
    mine = ports[args.deployment]
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    psc = pod.get("securityContext", {})
    sc = c.get("securityContext", {})
    out: list[str] = []
    uid = sc.get("runAsUser", psc.get("runAsUser"))
    gid = sc.get("runAsGroup", psc.get("runAsGroup"))
    if uid is None or not (sc.get("runAsNonRoot") or psc.get("runAsNonRoot")):
        raise SystemExit("smoke.py: the pod must name a non-root uid")
    out.append(f"--user={uid}:{gid}")
    if psc.get("fsGroup") is not None:
        out.append(f"--group-add={psc['fsGroup']}")
    if sc.get("readOnlyRootFilesystem"):
        out.append("--read-only")
    if sc.get("allowPrivilegeEscalation") is False:
        out.append("--security-opt=no-new-privileges")
    for cap in sc.get("capabilities", {}).get("drop", []):
        out.append(f"--cap-drop={cap}")
    limits = c.get("resources", {}).get("limits", {})
    if "cpu" in limits:
        cpu = str(limits["cpu"])
        out.append(f"--cpus={int(cpu[:-1]) / 1000 if cpu.endswith('m') else float(cpu)}")
    if "memory" in limits:
        mem = str(limits["memory"])
        units = {"Ki": "k", "Mi": "m", "Gi": "g"}
        out.append(f"--memory={mem[:-2]}{units[mem[-2:]]}" if mem[-2:] in units else f"--memory={mem}")
    for e in c.get("env", []):
        name, value = e["name"], e.get("value", "")
        if name in ADDRESS_VARS:
            value = f"127.0.0.1:{mine[ADDRESS_VARS[name]]}"
        elif name in DOWNSTREAM_VARS:
            port = ports[DOWNSTREAM_VARS[name]]["grpc"]
            if value.startswith("dns:"):
                # A headless Service's name (one replica here): its container on the host's
                # loopback, over https when fusion has client TLS files, as on the cluster.
                tls = any(e2["name"].startswith("FUSION_DOWNSTREAM_C") for e2 in c.get("env", []))
                value = f"{'https' if tls else 'http'}://127.0.0.1:{port}"
            else:
                url = urlsplit(value)
                value = urlunsplit((url.scheme, f"127.0.0.1:{port}", url.path, "", ""))
        out.append(f"--env={name}={value}")
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    for m in c.get("volumeMounts", []):
        v = volumes[m["name"]]
        if "secret" in v:
            src = args.secrets / v["secret"]["secretName"]
            if not src.is_dir():
                raise SystemExit(f"smoke.py: no {src} for the Secret volume {m['name']}")
            out.append(f"--volume={src}:{m['mountPath']}:{'ro' if m.get('readOnly') else 'rw'}")
        elif "emptyDir" in v or "persistentVolumeClaim" in v:
            # Scratch space owned by the pod's user, as fsGroup makes it on a cluster.
            out.append(f"--tmpfs={m['mountPath']}:rw,nosuid,nodev,uid={uid},gid={gid}")
        else:
            raise SystemExit(f"smoke.py: volume {m['name']}: only secret, emptyDir and PVC volumes are mapped")
    print("\n".join(out))
    return 0


def probes(args: argparse.Namespace) -> int:
    dep = deployment(args.rendered, args.deployment)
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    for kind in ("readiness", "liveness"):
        p = c[f"{kind}Probe"]
        if "grpc" in p:
            if CONTAINER_PORTS.get(p["grpc"]["port"]) != "grpc":
                raise SystemExit(f"smoke.py: {kind} probe on an unknown port {p['grpc']['port']}")
            print(kind, "grpc", p["grpc"].get("service", ""))
        elif "tcpSocket" in p:
            print(kind, "tcp", CONTAINER_PORTS[p["tcpSocket"]["port"]])
        elif "httpGet" in p:
            print(kind, "http", CONTAINER_PORTS[p["httpGet"]["port"]], p["httpGet"].get("path", "/"))
        else:
            raise SystemExit(f"smoke.py: {kind} probe of a kind not mapped: {p}")
    return 0


def health(args: argparse.Namespace) -> int:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    if args.ca:
        creds = grpc.ssl_channel_credentials(
            root_certificates=Path(args.ca).read_bytes(),
            private_key=Path(args.key).read_bytes() if args.key else None,
            certificate_chain=Path(args.cert).read_bytes() if args.cert else None,
        )
        channel = grpc.secure_channel(args.addr, creds)
    else:
        channel = grpc.insecure_channel(args.addr)
    stub = health_pb2_grpc.HealthStub(channel)
    deadline = time.monotonic() + args.wait
    last = "no answer"
    while True:
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=args.service), timeout=2)
            last = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
            if reply.status == health_pb2.HealthCheckResponse.SERVING:
                print(last)
                return 0
        except grpc.RpcError as e:
            last = f"{e.code().name}: {e.details()}"
        if time.monotonic() >= deadline:
            print(last)
            return 1
        time.sleep(0.2)


def main() -> int:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("docker-args")
    d.add_argument("--rendered", type=Path, required=True)
    d.add_argument("--deployment", required=True)
    d.add_argument("--ports", type=Path, required=True)
    d.add_argument("--secrets", type=Path, required=True)
    p = sub.add_parser("probes")
    p.add_argument("--rendered", type=Path, required=True)
    p.add_argument("--deployment", required=True)
    h = sub.add_parser("health")
    h.add_argument("--addr", required=True)
    h.add_argument("--service", default="")
    h.add_argument("--ca")
    h.add_argument("--cert")
    h.add_argument("--key")
    h.add_argument("--wait", type=float, default=0.0)
    args = ap.parse_args()
    return {"docker-args": docker_args, "probes": probes, "health": health}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
