"""Experiment 2 (Figure 4) and the CNN rows of Tables 2 and 3: LeNet and AlexNet (scratch, pretrained)
trained on sampled subsets of the stimulus pool, each training a Ray Train run, tracked in MLflow.

Usage:
    python flows/data_sweep.py                                   # laptop profile, ./data
    python flows/data_sweep.py profile=paper data_root=/shared/data ray.address=auto
    python flows/data_sweep.py cnn.networks=[lenet] cnn.sizes=[100,1000] cnn.subsets=3
    python flows/data_sweep.py cnn.pretrained_weights=/models/alexnet-owt-7be5be79.pth
    python flows/data_sweep.py --help                            # every key, default and meaning

Makes the stimuli it needs (train, test, boundary, transfer sets) if missing. A killed sweep rerun with
the same config resumes: finished trainings are reused, unfinished ones restart from their last checkpoint
(one every cnn.checkpoint_steps SGD steps, at an epoch's end, and after the last epoch). Writes
DATA_ROOT/reports/data_sweep/<config digest>/ (predictions.parquet, table2_cnn.*, table3_cnn.*,
figure4.png, summary.json); the MLflow parent run has one child per training (and per network not run,
with why).

Training, as the paper states: SGD, lr 0.01 (LeNet, fine-tuning every layer of the pretrained AlexNet under
a new two-way head) and 0.2 (AlexNet from scratch). Our choices,
all in cnn.* and logged as params: momentum 0.9, weight decay 5e-4, cross-entropy on two outputs; a
linear lr warmup (cnn.warmup_steps) and gradient-norm clipping (cnn.clip_norm, the clipped fraction of
steps is logged per epoch) so that lr 0.2 does not diverge (a NaN loss stops the training with an error,
never silently); a constant rate after the warmup (the paper states no schedule), except in the paper
profile, where it decays as a half cosine to 0 over the training (cnn.lr_schedule=cosine; LeNet on the
200k pool: README); inputs resized from the 256 px stimuli to cnn.lenet_size / cnn.alexnet_size, ImageNet
normalisation; random left-right mirroring (stability is mirror-invariant); cnn.epochs passes, or more
for small sets so that each model gets at least cnn.min_steps SGD steps; no early stopping (no validation
split is taken from the training set). Pretrained AlexNet loads a local torchvision-format state dict
(cnn.pretrained_weights); without it its rows say "not run" and why, and a named file that is missing or
not such a state dict stops the flow at its command line.
"""
import sys
import time

from conf import ConfigError
from conf.cli import answer_early, checked, parse_cli, run_script

answer_early(__name__, __doc__)  # --help and a bad key: answered before the imports below load torch and Ray

from tasks import cnn  # noqa: E402
from tasks.preflight import preflight  # noqa: E402
from tasks.runtime import init_ray  # noqa: E402
from tasks.stimuli import ensure_datasets  # noqa: E402
from tasks.tables import published_results  # noqa: E402
from tasks.tracking import flow_run, ui_lines  # noqa: E402


def check_inputs(cfg):
    preflight(cfg, ["train", *cnn.EVAL_SETS])
    trials, not_run = cnn.plan(cfg)
    if not trials:  # else every set, the 200,000-image pool too, is rendered for nothing
        raise ConfigError("cnn.networks: nothing to train: "
                          + "; ".join(f"{net}: {why}" for net, why in not_run.items()))


def main(argv=None):
    cfg = parse_cli(argv, __doc__, check_inputs)  # every config error before any compute
    checked(init_ray, cfg.ray)  # an unreachable ray.address: exit 2 naming it
    checked(cnn.use_gpu, cfg)  # cnn.device=gpu on a cluster without enough GPUs: before any stage
    t0 = time.perf_counter()
    ensure_datasets(cfg, ["train", *cnn.EVAL_SETS])
    with flow_run(cfg, "data_sweep") as run:
        run.log_datasets(["train", *cnn.EVAL_SETS])
        sweep = cnn.run_sweep(cfg, run)
        paths = cnn.write_reports(cfg, sweep, published_results())
        for p in paths.values():
            run.log_artifact(p, "reports")
        run.log_metrics({"sweep_seconds": time.perf_counter() - t0, "n_trainings": len(sweep["records"])})
    print((paths["table2_cnn_md"]).read_text())
    print(f"reports in {paths['figure4'].parent}; done in {time.perf_counter() - t0:.0f} s\n{ui_lines(cfg, run)}")
    return sweep, paths


if __name__ == "__main__":
    run_script(main, sys.argv[1:])
