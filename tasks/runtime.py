"""Starting or joining Ray, the same way in every flow."""
from __future__ import annotations

import os

import ray


def init_ray(ray_conf) -> None:
    """Join `ray.address` (or RAY_ADDRESS), else start a local Ray with `ray.num_cpus` CPUs (0 = all)."""
    if ray.is_initialized():
        return
    address = ray_conf.address or os.environ.get("RAY_ADDRESS") or None
    if address:
        try:
            ray.init(address=address)
        except ConnectionError as e:  # name the setting, not only Ray's internals
            source = "ray.address" if ray_conf.address else "RAY_ADDRESS"
            raise ConnectionError(f"{source}={address}: no Ray cluster answered ({e}); leave ray.address "
                                  "and RAY_ADDRESS empty to start a local Ray") from None
    else:
        ray.init(num_cpus=ray_conf.num_cpus or None, include_dashboard=False)
