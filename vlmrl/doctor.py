"""`vlmrl doctor`: what is installed and reachable on this machine; exits 0 (2 only for bad arguments)."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
from pathlib import Path
from typing import Any

from vlmrl.core.errors import UserError

DISTRIBUTIONS = (
    "torch",
    "torchvision",
    "open_clip_torch",
    "stable-baselines3",
    "gymnasium",
    "carla",
    "numpy",
)
OPEN_CLIP_WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl doctor` and its options (the CARLA server to probe, --json)."""
    parser = subparsers.add_parser(
        "doctor", help="print what is installed and reachable (versions, CUDA, weights, CARLA)"
    )
    parser.add_argument(
        "--config", help="experiment config whose carla.host/port to probe (default: 127.0.0.1:2000)"
    )
    parser.add_argument("--host", help="CARLA server host (overrides the config)")
    parser.add_argument("--port", type=int, help="CARLA server port (overrides the config)")
    parser.add_argument(
        "--n-envs", type=int, help="probe the servers of this many parallel envs (default: the config's)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print versions, the accelerator, local VLM weights and the CARLA probe; 0 even when things are missing."""
    from vlmrl.config import load_config

    config = load_config(args.config)
    carla_cfg = config.carla
    if args.host is not None:
        carla_cfg.host = args.host
    if args.port is not None:
        if not 1 <= args.port <= 65535:
            raise UserError(f"--port must be a TCP port in 1..65535, got {args.port}")
        carla_cfg.port = args.port
        carla_cfg.ports = None
    n_envs = args.n_envs if args.n_envs is not None else config.train.n_envs
    if n_envs < 1:
        raise UserError(f"--n-envs must be at least 1, got {n_envs}")
    host = carla_cfg.host
    servers = [{"port": port, **probe_carla(host, port)} for port in carla_ports(carla_cfg, n_envs)]
    report: dict[str, Any] = {
        "versions": {name: _version(name) for name in DISTRIBUTIONS},
        "accelerator": _accelerator(),
        "cpu": _cpu(),
        "vlm_weights": local_vlm_weights(),
        "carla_server": servers[0],
        "carla_servers": servers,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print("vlmrl doctor")
    for name, version in report["versions"].items():
        print(f"  {name:<18} {version or 'not installed'}")
    print(f"  accelerator        {report['accelerator']}")
    cpu = report["cpu"]
    print(
        f"  CPU                {cpu['cores']} cores, {cpu['capability']}, "
        + ("native bf16" if cpu["native_bf16"] else "no native bf16")
        + (
            ": the cpu profile trains under bf16 autocast"
            if cpu["profile_bf16"]
            else ": the cpu profile trains in fp32"
        )
        + (
            "; SAC collects in a worker process"
            if cpu["profile_collect_in_worker"]
            else "; SAC collects between its updates"
        )
        + f" (usable cores: {cpu['usable_cpus']})"
    )
    weights = report["vlm_weights"]
    print(
        f"  VLM weights        {len(weights)} found locally"
        + (":" if weights else " (open_clip weights: none)")
    )
    for entry in weights:
        print(f"    - {entry['name']}  ({entry['path']})")
    for server in servers:
        print(
            f"  CARLA server       {host}:{server['port']} "
            + ("answers" if server["reachable"] else "not reachable")
            + (f" (server {server['server_version']})" if server.get("server_version") else "")
            + (f": {server['detail']}" if server.get("detail") else "")
        )
    return 0


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu() -> dict[str, Any]:
    """Core count, torch's vector capability, whether bf16 is native here, and what the cpu profile
    therefore chooses (asked of the profile itself): bf16 autocast, and SAC's collection worker."""
    import torch

    from vlmrl.core.machine import usable_cpus
    from vlmrl.rl.profiles import profile_changes
    from vlmrl.vlm.torch_encoder import cpu_supports_bf16

    changes = profile_changes("cpu", "sac")
    return {
        "cores": os.cpu_count(),
        "capability": torch.backends.cpu.get_cpu_capability(),
        "native_bf16": cpu_supports_bf16(),
        "usable_cpus": usable_cpus(),
        "profile_bf16": bool(changes.get("algo.autocast_bf16", False)),
        "profile_collect_in_worker": bool(changes.get("train.collect_in_worker", False)),
    }


def _accelerator() -> str:
    import torch

    if torch.cuda.is_available():
        return f"CUDA {torch.version.cuda}: " + ", ".join(
            torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())
        )
    return "CPU only (no CUDA device)"


def local_vlm_weights() -> list[dict[str, str]]:
    """open_clip weights in the Hugging Face cache (the layout `hf-hub:` and open_clip's pretrained tags use)."""
    hub_cache = Path(
        os.environ.get("HF_HUB_CACHE")
        or Path(os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface")) / "hub"
    )
    found = []
    for weights in sorted(hub_cache.glob("models--*/snapshots/*/*")):
        if weights.name in OPEN_CLIP_WEIGHT_FILES:
            repo = weights.parents[2].name.removeprefix("models--").replace("--", "/")
            found.append({"name": f"hf-hub:{repo}", "path": str(weights)})
    return found


def carla_ports(carla_cfg, n_envs: int) -> list[int]:
    """The server port of each of n_envs parallel envs (one UserError line when the config cannot give them)."""
    return [carla_cfg.port_for(rank) for rank in range(n_envs)]


def probe_carla(host: str, port: int, timeout_s: float = 1.0) -> dict:
    """Whether a CARLA server answers at host:port and its version (and the client's), or why not."""
    from vlmrl.carla.client import probe

    return probe(host, port, timeout_s)
