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
        ray.init(address=address)
    else:
        ray.init(num_cpus=ray_conf.num_cpus or None, include_dashboard=False)
