"""Starting or joining Ray, the same way in every flow."""
from __future__ import annotations

import functools
import importlib
import os

import ray

from conf import ConfigError
from conf.config import check_ray_address
from tasks.preflight import refused


def init_ray(ray_conf) -> None:
    """Join `ray.address` (or RAY_ADDRESS), else start a local Ray with `ray.num_cpus` CPUs (0 = all).

    An address nobody answers is a ConfigError naming the setting, within seconds: ray.init alone keeps
    retrying such an address for minutes (measured: over 2 min for 127.0.0.1:1)."""
    if ray.is_initialized():
        return
    address = ray_conf.address or os.environ.get("RAY_ADDRESS") or None
    if not address:
        ray.init(num_cpus=ray_conf.num_cpus or None, include_dashboard=False)
        return
    source = "ray.address" if ray_conf.address else "RAY_ADDRESS"
    if not ray_conf.address:  # ray.address was checked with the config; ray.init's ValueError is a traceback
        check_ray_address(address, source)
    hint = "; leave ray.address and RAY_ADDRESS empty to start a local Ray"
    why = _unreachable(address)
    if why:
        raise ConfigError(f"{source}={address}: no Ray cluster answered ({why}){hint}")
    try:
        ray.init(address=address)
    except ConnectionError as e:  # e.g. 'auto' with no cluster running: name the setting, not only Ray's internals
        raise ConfigError(f"{source}={address}: no Ray cluster answered ({e}){hint}") from None


def _unreachable(address: str) -> str | None:
    """Why host:port (or ray://host:port) takes no TCP connection, or None if it does or the address is
    another form ('auto', which Ray looks up itself)."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return refused(host.removeprefix("[").removesuffix("]"), int(port))  # [::1]:6379


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), 'unknown CPU' elsewhere: numeric libraries pick their
    kernels by it, and another kind of kernel rounds sums differently (README, determinism)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "unknown CPU")
    except OSError:
        return "unknown CPU"


@functools.cache
def blas_kernels() -> str:
    """What computes numpy's products in this process: its BLAS and the kernel family it picked for this CPU
    (OpenBLAS's `architecture`, e.g. 'openblas:Haswell'), the CPU model, and an OPENBLAS_CORETYPE override.
    The vision records it with each chunk: chunks from two families can differ in the last bits."""
    from threadpoolctl import threadpool_info

    importlib.import_module("numpy")  # loads its BLAS, which threadpoolctl finds among the loaded libraries

    libs = [i for i in threadpool_info() if i.get("user_api") == "blas"]
    # numpy's wheel bundles its own OpenBLAS (numpy.libs/); torch, if loaded, brings another
    own = [i for i in libs if "numpy" in i.get("filepath", "")] or libs
    blas = ",".join(sorted({f"{i.get('internal_api')}:{i.get('architecture') or 'unknown'}" for i in own})) or "unknown"
    override = f" OPENBLAS_CORETYPE={os.environ['OPENBLAS_CORETYPE']}" if "OPENBLAS_CORETYPE" in os.environ else ""
    return f"{blas} {cpu_model()}{override}"
