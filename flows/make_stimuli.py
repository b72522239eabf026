"""Render every dataset in stimuli.datasets (default: all ten) to Parquet under DATA_ROOT/stimuli/<dataset>/.

Usage:
    python flows/make_stimuli.py                                  # laptop profile, ./data
    python flows/make_stimuli.py profile=paper data_root=/shared/data ray.address=auto
    python flows/make_stimuli.py stimuli.datasets=[test,train] stimuli.n_train=5000
    python flows/make_stimuli.py --help                           # every key, default and meaning

Datasets: test (Experiment 1), train (CNN pool), boundary_vi1..4 and boundary_unstable (Experiment 3),
transfer3/4/5 (Experiment 4). A rerun reuses every finished shard; a killed run resumes where it stopped.
"""
import sys
import time

from conf.cli import answer_early, checked, parse_cli, run_script

answer_early(__name__, __doc__)  # --help and a bad key: answered before the imports below load Ray

from tasks.preflight import preflight  # noqa: E402
from tasks.runtime import init_ray  # noqa: E402
from tasks.stimuli import dataset_dir, ensure_datasets  # noqa: E402


def main(argv=None):
    cfg = parse_cli(argv, __doc__, lambda c: preflight(c, c.stimuli.datasets, tracking=False))
    checked(init_ray, cfg.ray)  # an unreachable ray.address: exit 2 naming it
    t0 = time.perf_counter()
    manifests = ensure_datasets(cfg)
    for name, m in manifests.items():
        print(f"{name:14s} {m['n_scenes']:7d} scenes  {dataset_dir(cfg, name)}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return manifests


if __name__ == "__main__":
    run_script(main, sys.argv[1:])
