"""CNNs end to end on real stimuli: networks, streaming data, exact resume, Ray Train sweep with MLflow."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from mlflow.tracking import MlflowClient

from cnn.data import TrainStream, make_source, subset_indices
from cnn.networks import AlexNet, LeNet, load_pretrained, read_weights
from cnn.train import TrainSpec, fit, lr_at
from conf import ConfigError, config_from_argv
from tasks import cnn as tcnn
from tasks.stimuli import dataset_files, ensure_datasets

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "flows"))
import data_sweep  # noqa: E402

STIMULI = ["stimuli.n_train=1000", "stimuli.n_test=200", "stimuli.n_boundary=4", "stimuli.n_transfer=6",
           "stimuli.chunk_size=250", "render.image_size=64", "render.view_size=16"]
# LeNet at 40 px, 10 epochs over 1,000 images: ~30 s on one core, the whole sweep path for real.
SWEEP = ["cnn.networks=[lenet,alexnet_pretrained]", "cnn.sizes=[1000]", "cnn.lenet_size=40", "cnn.epochs=10",
         "cnn.min_steps=0", "cnn.warmup_steps=100", "cnn.batch_size=32"]


def cfg_for(root, *extra):
    return config_from_argv([f"data_root={root}", *STIMULI, *extra])


@pytest.fixture(scope="module")
def data_root(tmp_path_factory, ray_session):
    root = tmp_path_factory.mktemp("cnn")
    ensure_datasets(cfg_for(root), ["train", *tcnn.EVAL_SETS], progress=False)
    return root


# ------------------------------------------------------------------ networks

# torchvision.models.alexnet().state_dict(): names and shapes, written out (torchvision is not installed).
TORCHVISION_ALEXNET = {
    "features.0.weight": (64, 3, 11, 11), "features.0.bias": (64,),
    "features.3.weight": (192, 64, 5, 5), "features.3.bias": (192,),
    "features.6.weight": (384, 192, 3, 3), "features.6.bias": (384,),
    "features.8.weight": (256, 384, 3, 3), "features.8.bias": (256,),
    "features.10.weight": (256, 256, 3, 3), "features.10.bias": (256,),
    "classifier.1.weight": (4096, 9216), "classifier.1.bias": (4096,),
    "classifier.4.weight": (4096, 4096), "classifier.4.bias": (4096,),
    "classifier.6.weight": (1000, 4096), "classifier.6.bias": (1000,),
}


def test_alexnet_loads_a_torchvision_state_dict_but_its_head(tmp_path):
    g = torch.Generator().manual_seed(0)
    imagenet = {k: torch.randn(s, generator=g) for k, s in TORCHVISION_ALEXNET.items()}
    model = AlexNet()
    assert set(model.state_dict()) == set(TORCHVISION_ALEXNET)
    head = model.classifier[6].weight.detach().clone()
    torch.save(imagenet, tmp_path / "alexnet.pth")
    loaded = load_pretrained(model, read_weights(tmp_path / "alexnet.pth"))
    assert len(loaded) == 14
    for k in loaded:
        assert torch.equal(model.state_dict()[k], imagenet[k]), k
    assert model.classifier[6].weight.shape == (2, 4096) and torch.equal(model.classifier[6].weight, head)
    assert model(torch.zeros(1, 3, 96, 96)).shape == (1, 2)
    bad = dict(imagenet, **{"features.3.weight": torch.zeros(192, 64, 3, 3)})
    with pytest.raises(ValueError, match="features.3.weight"):
        load_pretrained(AlexNet(), bad)
    # through the config: a usable file runs; a named file that is missing or bad is an error (none named: not run)
    assert tcnn.pretrained_status(cfg_for(tmp_path, f"cnn.pretrained_weights={tmp_path / 'alexnet.pth'}")) is None
    with pytest.raises(ConfigError, match=f"cnn.pretrained_weights: {tmp_path}/x does not exist"):
        tcnn.pretrained_status(cfg_for(tmp_path, f"cnn.pretrained_weights={tmp_path}/x"))
    torch.save({"features.0.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ConfigError) as e:
        tcnn.pretrained_status(cfg_for(tmp_path, f"cnn.pretrained_weights={tmp_path / 'bad.pth'}"))
    assert str(e.value).endswith("(KeyError: pretrained weights lack 13 AlexNet keys, first 'features.0.bias')")
    # a file that is no torch.save output, or holds no state dict, says so (not the unpickler's "KeyError: 101")
    (tmp_path / "text.pth").write_text("not weights\n")
    torch.save(torch.zeros(3), tmp_path / "tensor.pth")
    for name, why in (("text", "torch.load cannot read it, so it is no file written by torch.save"),
                      ("tensor", "it holds a Tensor, not a state dict (parameter names to tensors)")):
        with pytest.raises(ConfigError) as e:
            tcnn.pretrained_status(cfg_for(tmp_path, f"cnn.pretrained_weights={tmp_path / name}.pth"))
        assert str(e.value).startswith(f"cnn.pretrained_weights: {tmp_path / name}.pth is not a usable AlexNet "
                                       f"state dict (ValueError: {why}"), str(e.value)
    with pytest.raises(ConfigError, match=f"cnn.pretrained_weights: {tmp_path} is not a file"):
        tcnn.pretrained_status(cfg_for(tmp_path, f"cnn.pretrained_weights={tmp_path}"))
    # a corrupt file (a NaN, or integers) is refused before any training, not found as a diverged loss
    for name, value in (("nan", torch.full((4096,), float("nan"))), ("int", torch.zeros(4096, dtype=torch.int64))):
        torch.save(dict(imagenet, **{"classifier.4.bias": value}), tmp_path / f"{name}.pth")
        with pytest.raises(ConfigError, match="'classifier.4.bias' is not all finite floating-point"):
            tcnn.pretrained_status(cfg_for(tmp_path, f"cnn.pretrained_weights={tmp_path / name}.pth"))
    assert LeNet(64)(torch.zeros(2, 3, 64, 64)).shape == (2, 2)


def test_pretrained_alexnet_fine_tunes_from_the_file_on_ray_train(data_root, tmp_path):
    """The worker loads the named file: after a few SGD steps the conv weights are still the file's, nearly,
    with a new two-way head. The training is keyed by the file's content, not its name."""
    g = torch.Generator().manual_seed(1)
    imagenet = {k: 0.01 * torch.randn(s, generator=g) for k, s in TORCHVISION_ALEXNET.items()}
    weights = tmp_path / "alexnet.pth"
    torch.save(imagenet, weights)
    args = ["cnn.networks=[alexnet_pretrained]", "cnn.sizes=[100]", "cnn.alexnet_size=63", "cnn.epochs=1",
            "cnn.min_steps=0", "cnn.warmup_steps=2", "cnn.batch_size=32"]
    cfg = cfg_for(data_root, *args, f"cnn.pretrained_weights={weights}")
    t = tcnn.Trial("alexnet_pretrained", 100, 0)
    rec = tcnn.fit_trial(cfg, t, gpu=False)
    assert [h["epoch"] for h in rec["history"]] == [0] and rec["predictions"].num_rows == 200 + 5 * 4 + 3 * 6
    w = rec["weights"]
    assert w["classifier.6.weight"].shape == (2, 4096)
    for k in ("features.0.weight", "classifier.1.weight"):
        moved = (w[k] - imagenet[k]).abs().max().item()
        assert 0 < moved < 0.01, (k, moved)  # fine-tuned from the file (a fresh init is ~0.1 away), and trained
    digest = tcnn.train_digest(cfg, t, tcnn.train_spec(cfg, t), gpu=False)
    moved_file = tmp_path / "elsewhere.pth"
    weights.rename(moved_file)
    same = cfg_for(data_root, *args, f"cnn.pretrained_weights={moved_file}")
    assert tcnn.train_digest(same, t, tcnn.train_spec(same, t), gpu=False) == digest  # the same file under another name
    torch.save(dict(imagenet, **{"features.0.bias": torch.ones(64)}), moved_file)
    assert tcnn.train_digest(same, t, tcnn.train_spec(same, t), gpu=False) != digest  # replaced: a new training


def test_a_worker_names_a_weights_file_missing_on_its_node_or_not_the_drivers(tmp_path):
    """On a cluster each node reads cnn.pretrained_weights itself: the worker's check names a file missing
    there as missing (not as unreadable) and refuses one that is not the driver's (by content)."""
    import socket
    from tasks.cnn_train import worker_weights
    from tasks.store import file_digest
    drivers, other = tmp_path / "driver.pth", tmp_path / "other.pth"
    torch.save({"w": torch.zeros(3)}, drivers)
    torch.save({"w": torch.ones(3)}, other)
    digest = file_digest(drivers)
    assert torch.equal(worker_weights(str(drivers), digest)["w"], torch.zeros(3))
    with pytest.raises(FileNotFoundError, match=rf"cnn.pretrained_weights: .*gone.pth on node "
                                                rf"{socket.gethostname()}: no such file; put it on storage every node"):
        worker_weights(str(tmp_path / "gone.pth"), digest)
    with pytest.raises(ValueError, match=rf"other.pth on node .*: not the driver's file .*the driver's {digest}"):
        worker_weights(str(other), digest)


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"cnn.sizes\[1\]"):
        tcnn.sizes(cfg_for(tmp_path, "cnn.sizes=[100,5000]"))
    with pytest.raises(ConfigError, match="cnn.networks"):
        cfg_for(tmp_path, "cnn.networks=[resnet]")
    with pytest.raises(ConfigError, match="cnn.lr_alexnet"):
        cfg_for(tmp_path, "cnn.lr_alexnet=0")
    with pytest.raises(ConfigError, match="cnn.lr_schedule.*constant, cosine"):
        cfg_for(tmp_path, "cnn.lr_schedule=step")


def test_learning_rate_warms_up_then_decays_to_zero_with_the_cosine(tmp_path):
    cfg = cfg_for(tmp_path, "cnn.num_workers=2", "cnn.epochs=3", "cnn.min_steps=0", "cnn.batch_size=64",
                  "cnn.warmup_steps=4", "cnn.lr_schedule=cosine")
    spec = tcnn.train_spec(cfg, tcnn.Trial("lenet", 1000, 0))
    assert spec.lr_schedule == "cosine" and spec.total_steps == 3 * 16  # 16 batches, each shared by both workers
    lrs = [lr_at(spec, k) for k in range(spec.total_steps + 1)]
    assert lrs[0] < lrs[10] and max(lrs) <= spec.lr and lrs[-1] == 0.0
    assert all(a >= b for a, b in zip(lrs[spec.warmup_steps:], lrs[spec.warmup_steps + 1:]))
    flat = TrainSpec(**{**spec.__dict__, "lr_schedule": "constant"})
    assert lr_at(flat, 10_000) == spec.lr


# ------------------------------------------------------------------ data and resuming

def test_subsets_are_seeded_and_the_stream_covers_them(data_root):
    cfg = cfg_for(data_root)
    a, b = subset_indices(1000, 100, cfg.seed, 0), subset_indices(1000, 100, cfg.seed, 1)
    assert np.array_equal(a, subset_indices(1000, 100, cfg.seed, 0)) and not np.array_equal(a, b)
    assert len(set(a)) == 100 and np.array_equal(subset_indices(1000, 1000, cfg.seed, 0), np.arange(1000))
    src = make_source(dataset_files(cfg, "train"), a)
    for cache_mb in (1024.0, 0.0):  # held decoded, and streamed from the shards
        s = TrainStream(src, 32, 16, (cfg.seed, "x"), augment=False, cache_mb=cache_mb, window=40)
        assert s.cached == (cache_mb > 0)
        batches = list(s)
        assert [n for _, _, n in batches] == [16] * 6 + [4] and len(batches) == s.n_batches() == 7
        assert sum(len(y) for _, y, _ in batches) == 100


def _batches(stream):
    return [(x, y, n) for x, y, n in stream]


def test_the_epoch_is_the_same_whatever_the_shards_the_cache_or_the_workers(data_root, tmp_path):
    """The order, the flips and the batches come from the seed and the subset only: the same pool cut into
    other Parquet shards, cached or streamed, gives the same batches, and with 2 or 3 workers each takes a
    share of every one of them (the shares, joined, are the single worker's batch)."""
    cfg = cfg_for(data_root)
    files = dataset_files(cfg, "train")
    pool = pa.concat_tables([pq.read_table(f) for f in files])
    other = []
    for k, (a, b) in enumerate([(0, 90), (90, 400), (400, 410), (410, 1000)]):  # not the pool's 4 x 250
        other.append(tmp_path / f"shard-{k}.parquet")
        pq.write_table(pool.slice(a, b - a), other[-1])
    idx = subset_indices(1000, 150, cfg.seed, 0)
    seeds = (cfg.seed, "layout")

    def stream(fs, cache_mb, rank=0, world=1):
        return TrainStream(make_source(fs, idx), 24, 32, seeds, True, cache_mb=cache_mb, window=64,
                           rank=rank, world=world)
    ref = _batches(stream(files, 1024.0))
    assert len(ref) == 5 and [n for *_, n in ref] == [32, 32, 32, 32, 22]
    for fs, cache_mb in ((files, 0.0), (other, 0.0), (other, 1024.0)):
        got = _batches(stream(fs, cache_mb))
        assert len(got) == len(ref)  # zip alone would pass a stream that drops batches
        assert all(torch.equal(x, u) and torch.equal(y, v) and n == m for (x, y, n), (u, v, m) in zip(got, ref))
    for world in (2, 3):
        shares = [_batches(stream(other, 0.0, r, world)) for r in range(world)]
        assert all(len(s) == len(ref) for s in shares)  # lockstep: a share of every batch
        for b, (x, y, n) in enumerate(ref):
            assert torch.equal(torch.cat([s[b][0] for s in shares]), x)
            assert torch.equal(torch.cat([s[b][1] for s in shares]), y) and {s[b][2] for s in shares} == {n}


def test_predictions_do_not_depend_on_the_shards(data_root, tmp_path):
    """Evaluation batches run across shard boundaries, so the same images cut into other Parquet shards
    (another stimuli.chunk_size, an execution key) give bit-identical p_fall: on a CPU a network's output
    for an image can move in its last bit with the batch around it."""
    from cnn.evaluate import predict
    cfg = cfg_for(data_root)
    files = dataset_files(cfg, "train")
    pool = pa.concat_tables([pq.read_table(f) for f in files]).slice(0, 300)
    layouts = {"one": [(0, 300)], "uneven": [(0, 2), (2, 131), (131, 133), (133, 300)]}
    torch.manual_seed(0)
    model = LeNet(32)
    got = {}
    for name, cuts in layouts.items():
        fs = []
        for k, (a, b) in enumerate(cuts):
            fs.append(tmp_path / f"{name}-{k}.parquet")
            pq.write_table(pool.slice(a, b - a), fs[-1])
        got[name] = predict(model, make_source(fs), 32, batch_size=64)
    assert got["one"]["scene_id"] == got["uneven"]["scene_id"] == pool.column("scene_id").to_pylist()
    assert np.array_equal(got["one"]["p_fall"], got["uneven"]["p_fall"])  # bit for bit
    assert np.array_equal(got["one"]["stable"], pool.column("stable").to_numpy(zero_copy_only=False))


def test_resumed_training_equals_an_uninterrupted_one(data_root, tmp_path):
    cfg = cfg_for(data_root)
    spec = TrainSpec("lenet", 32, 0.01, 0.9, 5e-4, 32, 3, 5, 5.0, True, (cfg.seed, "lenet", 200, 0))
    src = make_source(dataset_files(cfg, "train"), subset_indices(1000, 200, cfg.seed, 0))

    def stream():
        return TrainStream(src, 32, 32, spec.seed_parts, True)
    whole, hist = fit(spec, stream())
    saved = []
    fit(spec, stream(), on_epoch=lambda s: torch.save(s, tmp_path / f"e{s['epoch']}.pt") or saved.append(1),
        stop_after=0)
    assert saved == [1]
    checkpoint = torch.load(tmp_path / "e0.pt", weights_only=False)
    resumed, hist2 = fit(spec, stream(), saved=checkpoint)
    assert [h["epoch"] for h in hist2] == [0, 1, 2] and hist2[2]["train_loss"] == hist[2]["train_loss"]
    # epoch 0 came from the checkpoint, not from training again (a rerun would time it anew)
    assert hist2[0] == checkpoint["history"][0] and hist2[0]["epoch_seconds"] != hist[0]["epoch_seconds"]
    for (k, v), w in zip(whole.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(v, w), k


def test_ray_train_resumes_from_its_checkpoint_and_trains_a_damaged_run_again(data_root):
    """A TorchTrainer stopped after epoch 0, refit with the same RunConfig name, ends with the weights of a
    plain uninterrupted loop.

    Ray Train rewrites its checkpoint snapshot in place: a kill can leave it cut short, and a cleanup
    stopped half way can leave it naming a deleted checkpoint, and Ray then refuses the run for ever. Such
    a run is moved aside and trained from the start, to the numbers of the undamaged one. (One test: the
    stopped run is made once, for both; each Ray Train fit costs ~30 s of process starts here.)"""
    import shutil
    cfg = cfg_for(data_root, "cnn.sizes=[200]", "cnn.lenet_size=32", "cnn.epochs=3", "cnn.min_steps=0",
                  "cnn.warmup_steps=5", "cnn.batch_size=32", "cnn.keep_checkpoints=true")
    t = tcnn.Trial("lenet", 200, 0)
    first = tcnn.fit_trial(cfg, t, gpu=False, stop_after=0)
    assert first["predictions"] is None and [h["epoch"] for h in first["history"]] == [0]
    folder = first["storage"]
    stopped = folder.with_name(folder.name + ".stopped")
    shutil.copytree(folder, stopped)  # the run as the stop left it, damaged below
    rec = tcnn.fit_trial(cfg, t, gpu=False)
    assert [h["epoch"] for h in rec["history"]] == [0, 1, 2]
    assert rec["history"][0] == first["history"][0]  # restored from the checkpoint, not trained (and timed) again
    assert rec["predictions"].num_rows == 200 + 5 * 4 + 3 * 6  # test, 5 boundary sets, 3 transfer sets
    spec = tcnn.train_spec(cfg, t)
    torch.set_num_threads(1)  # the worker's thread count: same arithmetic, same bits
    plain, _ = fit(spec, TrainStream(make_source(dataset_files(cfg, "train"), subset_indices(1000, 200, cfg.seed, 0)),
                                     32, 32, spec.seed_parts, True))
    for k, v in plain.state_dict().items():
        assert torch.equal(v, rec["weights"][k]), k

    shutil.rmtree(folder)
    stopped.rename(folder)
    snapshot = folder / tcnn.SNAPSHOT
    assert tcnn.resume_problem(folder) is None and tcnn.resume_problem(folder.parent / "none") is None
    good = snapshot.read_text()
    checkpoint = json.loads(good)["checkpoint_results"][0]["checkpoint_dir_name"]
    snapshot.write_text(good[:len(good) // 2])
    assert "unreadable" in tcnn.resume_problem(folder)
    snapshot.write_text(json.dumps({**json.loads(good), "ray_version": "2.0.0"}))
    assert tcnn.resume_problem(folder) is None  # another Ray's snapshot that reads: Ray resumes it
    snapshot.write_text(good)
    shutil.rmtree(folder / checkpoint)
    assert f"checkpoint {checkpoint} is gone" in tcnn.resume_problem(folder)
    again = tcnn.fit_trial(cfg, t, gpu=False)  # Ray itself: CheckpointManagerInitializationError
    assert [h["epoch"] for h in again["history"]] == [0, 1, 2] and (folder.parent / f"{folder.name}.unusable").is_dir()
    assert again["history"][0]["train_loss"] == first["history"][0]["train_loss"]  # trained again, the same
    assert again["history"][0]["epoch_seconds"] != first["history"][0]["epoch_seconds"]  # not restored
    for k, v in rec["weights"].items():  # the end of the undamaged run, to the bit
        assert torch.equal(v, again["weights"][k]), k


def test_two_ray_train_workers_train_the_one_workers_network(data_root):
    """Two data-parallel workers (DDP over gloo) share every batch: the same steps, schedule and data as
    one worker, so LeNet (no dropout) ends where a plain single-worker loop does, to float rounding of the
    split sums. Before, each worker took whole batches: twice the batch, half the steps."""
    cfg = cfg_for(data_root, "cnn.sizes=[200]", "cnn.lenet_size=32", "cnn.epochs=2", "cnn.min_steps=0",
                  "cnn.warmup_steps=5", "cnn.batch_size=32", "cnn.num_workers=2", "cnn.cpus_per_worker=1")
    t = tcnn.Trial("lenet", 200, 0)
    rec = tcnn.fit_trial(cfg, t, gpu=False)
    spec = tcnn.train_spec(cfg, t)
    assert spec.total_steps == 2 * 7 and rec["history"][-1]["images"] < 200  # each worker saw its shares
    torch.set_num_threads(1)
    plain, _ = fit(spec, TrainStream(make_source(dataset_files(cfg, "train"), subset_indices(1000, 200, cfg.seed, 0)),
                                     32, 32, spec.seed_parts, True))
    # the README: 1.5e-8 measured here; 1e-7 allowed, since float32 sums split in two round by the CPU
    worst = max(float((v - rec["weights"][k]).abs().max()) for k, v in plain.state_dict().items())
    print(f"two workers vs one: largest weight difference {worst:.3g}")
    assert worst <= 1e-7, worst
    # both workers' kernels, gathered: one machine, so one kind, named once
    assert {h["kernels"] for h in rec["history"]} == {tcnn.kernels(torch.device("cpu"))}


GATHER = """import sys, torch
from tasks.cnn_train import every_worker
rank, port = int(sys.argv[1]), sys.argv[2]
torch.distributed.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
print(every_worker(("cpu:AVX512 Intel Xeon", "cpu:AVX2 AMD EPYC")[rank], 2))
torch.distributed.destroy_process_group()
"""


def test_a_training_records_the_kernels_of_every_worker():
    """Each data-parallel worker computes its share of every batch, so a mixed cluster's record must
    name each worker's kernels (it named rank 0's only). Two real gloo processes that report two kinds."""
    from helpers import free_port
    port, root = str(free_port()), Path(__file__).resolve().parents[1]
    procs = [subprocess.Popen([sys.executable, "-c", GATHER, str(r), port], cwd=root, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for r in (0, 1)]
    try:
        outs = [p.communicate(timeout=120) for p in procs]
    finally:  # one that died early leaves the other waiting for it in init_process_group
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    assert [o[0].strip() for o in outs] == ["cpu:AVX2 AMD EPYC | cpu:AVX512 Intel Xeon"] * 2


def test_ray_train_settings_are_ones_ray_train_reads_and_a_users_value_wins(monkeypatch):
    """The trainings' Ray Train settings (a 0.5 s controller poll, no preemption watcher, no metrics) are
    environment variables: a name Ray Train no longer reads would be ignored silently, so check each
    against Ray Train's own constants, and that the controller's two are passed on to it."""
    from ray.train.v2._internal import constants as rtc
    from tasks.cnn_train import RAY_TRAIN_ENV, ray_train_defaults
    assert set(RAY_TRAIN_ENV) == {rtc.HEALTH_CHECK_INTERVAL_S_ENV_VAR, rtc.ENABLE_PREEMPTION_WATCHER_ENV_VAR,
                                  rtc.METRICS_ENABLED_ENV_VAR}
    assert {rtc.HEALTH_CHECK_INTERVAL_S_ENV_VAR, rtc.ENABLE_PREEMPTION_WATCHER_ENV_VAR} <= set(rtc.ENV_VARS_TO_PROPAGATE)
    for var in RAY_TRAIN_ENV:  # set, then removed: so monkeypatch puts back what was there before, if anything
        monkeypatch.setenv(var, "unset")
        monkeypatch.delenv(var)
    monkeypatch.setenv(rtc.HEALTH_CHECK_INTERVAL_S_ENV_VAR, "3")
    ray_train_defaults()
    assert os.environ[rtc.HEALTH_CHECK_INTERVAL_S_ENV_VAR] == "3"
    assert os.environ[rtc.METRICS_ENABLED_ENV_VAR] == "0" == os.environ[rtc.ENABLE_PREEMPTION_WATCHER_ENV_VAR]


# ------------------------------------------------------------------ the sweep flow

def test_sweep_trains_on_ray_and_tracks_in_mlflow(data_root, tmp_path, monkeypatch):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.chdir(data_root.parent)  # a relative data_root, as flows are usually called
    args = [f"data_root={data_root.name}", *STIMULI, *SWEEP, f"tracking.uri={uri}"]
    sweep, paths = data_sweep.main(args)
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("data_sweep")
    runs = client.search_runs([exp.experiment_id])
    parent = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = {r.data.tags["mlflow.runName"]: r for r in runs if "mlflow.parentRunId" in r.data.tags}
    assert len(parent) == 1 and parent[0].info.status == "FINISHED"
    assert set(children) == {"lenet-n1000-s0", "alexnet_pretrained-not-run"}
    assert all(c.data.tags["mlflow.parentRunId"] == parent[0].info.run_id for c in children.values())
    used = client.get_run(parent[0].info.run_id).inputs.dataset_inputs  # the sets it trained and evaluated on
    assert sorted(d.dataset.name for d in used) == sorted(["train", *tcnn.EVAL_SETS])
    lenet = children["lenet-n1000-s0"]
    assert lenet.data.params["lr"] == "0.01" and lenet.data.params["network"] == "lenet"
    assert lenet.data.params["train_size"] == "1000" and lenet.data.params["image_size"] == "40"
    assert lenet.data.params["kernels"].startswith(f"cpu:{torch.backends.cpu.get_cpu_capability()} ")  # what ran it
    history = client.get_metric_history(lenet.info.run_id, "train_loss")
    assert [m.step for m in history] == list(range(10)) and history[-1].value < history[0].value
    # beats chance on 200 held-out, balanced test images (chance reaches 60% with p < 0.003)
    assert lenet.data.metrics["test_acc_all"] > 60.0
    assert "cnn.pretrained_weights" in children["alexnet_pretrained-not-run"].data.tags["reason"]
    preds = pq.read_table(paths["predictions"]).to_pandas()
    assert set(preds.columns) >= {"scene_id", "model", "train_size", "subset", "p_fall", "pred_fall"}
    assert len(preds) == 200 + 5 * 4 + 3 * 6 and preds["p_fall"].between(0, 1).all()
    assert (preds["pred_fall"] == (preds["p_fall"] > 0.5)).all()
    test = preds[preds.dataset == "test"]
    assert 100 * ((test.pred_fall != test.stable).mean()) == pytest.approx(lenet.data.metrics["test_acc_all"])
    table2 = paths["table2_cnn_md"].read_text()
    assert "not run" in table2 and "lenet(1000)" in table2
    assert paths["figure4"].read_bytes()[:4] == b"\x89PNG"
    # the training set's share of stable towers (here the whole pool), in the child run and Table 2
    pool = pa.concat_tables([pq.read_table(f) for f in dataset_files(cfg_for(data_root), "train")])
    share = 100 * np.mean(pool.column("stable").to_pylist())
    assert lenet.data.metrics["train_stable_pct"] == pytest.approx(share)
    assert f"| lenet | 1000 | 1 | {round(share, 1)} |" in table2
    # a rerun reuses the finished training (no refit) and logs it again under a new parent; a record
    # written before the stable share was kept gets it from the pool
    meta_file, = (tcnn.cnn_dir(cfg_for(data_root)) / "trials").glob("lenet-n1000-s0-*.json")
    meta = json.loads(meta_file.read_text())
    del meta["train_stable_pct"]
    meta_file.write_text(json.dumps(meta))
    sweep2, _ = data_sweep.main(args)
    assert sweep2["records"][0]["train_stable_pct"] == pytest.approx(share)
    assert sweep2["records"][0]["metrics"] == sweep["records"][0]["metrics"]
    assert sweep2["records"][0]["fit_seconds"] == sweep["records"][0]["fit_seconds"]
    again = client.search_runs([exp.experiment_id])
    assert len(again) == 2 * len(runs)
    relogged = [r for r in again if r.info.run_id not in {x.info.run_id for x in runs} and r.info.run_name == lenet.info.run_name]
    assert len(relogged) == 1 and relogged[0].data.tags["reused"] == "true" and lenet.data.tags["reused"] == "false"


def test_only_the_papers_training_sizes_sit_beside_its_rows():
    """Table 2 puts our 1,000 and 200,000-image rows beside the paper's; a smaller profile's largest
    size (here 2,000) gets no published row, rather than the 200k one. A network with one answer for
    every image is flagged."""
    from cnn.report import table2
    from tasks.tables import published_results
    s = {"n_models": 1, "test_acc_stable": 60.0, "test_acc_unstable": 70.0, "test_acc_all": 65.0,
         "train_stable_pct_min": 52.0, "train_stable_pct_max": 52.0}
    rows = table2({("lenet", n): s for n in (1000, 2000, 200_000)}, ["lenet"], {}, published_results())
    assert [(r["train_size"], r["paper_row"]) for r in rows] == [(1000, "lenet(1000)"), (2000, ""),
                                                                 (200_000, "lenet(200k)")]
    published = published_results()["table2_asymmetry"]["rows"]["lenet(200k)"]
    assert [rows[2][f"paper_{c}"] for c in ("stable", "unstable", "all")] == published
    assert rows[1]["paper_all"] == ""
    only_2000 = table2({("lenet", 2000): s}, ["lenet"], {}, published_results())
    assert only_2000[0]["paper_row"] == "" and only_2000[0]["status"] == "trained"
    # a network that answers 'fall' to every image is flagged, not shown as a plain 50%; counted per model
    from tasks.cnn import summarize
    always_fall = {"test_acc_stable": 0.0, "test_acc_unstable": 100.0, "test_acc_all": 50.0}
    records = [{"network": "alexnet", "train_size": 500, "metrics": m, "train_stable_pct": p}
               for m, p in ((always_fall, 47.4), (s, 58.0), (always_fall, 41.0))]
    summary = summarize([{**r, "metrics": {k: r["metrics"][k] for k in always_fall}} for r in records])
    assert summary[("alexnet", 500)]["n_one_answer"] == 2
    assert table2(summary, ["alexnet"], {}, published_results())[0]["train_stable_pct"] == "41.0-58.0"
    assert rows[0]["train_stable_pct"] == "52.0"
    assert table2(summary, ["alexnet"], {}, published_results())[0]["status"] == \
        "trained, but 2 of 3 model(s) give one answer to every test image"


def test_experiments_3_and_4_say_which_cnns_are_not_trained_yet(data_root):
    from tasks.experiments34 import cnn_predictions
    cfg = cfg_for(data_root, "cnn.networks=[lenet,alexnet_pretrained]", "cnn.sizes=[100]", "cnn.subsets=2")
    table, missing = cnn_predictions(cfg)
    assert table is None
    assert set(missing) == {"lenet-n100-s0", "lenet-n100-s1", "alexnet_pretrained"}
    assert missing["lenet-n100-s0"].startswith("not trained yet: run flows/data_sweep.py")
    assert "cnn.pretrained_weights" in missing["alexnet_pretrained"]


def test_a_diverging_training_stops_the_sweep_with_its_error(data_root, tmp_path, monkeypatch):
    """A NaN loss is an error that reaches the user, never a silently recorded model: the flow raises with
    the worker's message, its MLflow parent run ends FAILED and no training record is written."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = [f"data_root={data_root}", *STIMULI, "cnn.networks=[lenet]", "cnn.sizes=[100]", "cnn.lenet_size=32",
            "cnn.epochs=1", "cnn.min_steps=0", "cnn.warmup_steps=0", "cnn.clip_norm=0", "cnn.lr_lenet=1e12",
            f"tracking.uri={uri}"]
    with pytest.raises(Exception) as failed:
        data_sweep.main(args)
    assert "lenet: loss is " in str(failed.value) and "lower the lr" in str(failed.value)
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("data_sweep").experiment_id])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 1 and parents[0].info.status == "FAILED"
    assert not [r for r in runs if r.data.tags.get("status") == "finished"]
    cfg = cfg_for(data_root, *args[1 + len(STIMULI):])
    t = tcnn.plan(cfg)[0][0]
    meta_path, _ = tcnn.trial_paths(cfg, t, tcnn.trial_digest(cfg, t, tcnn.train_spec(cfg, t), gpu=False))
    assert not meta_path.exists()


@pytest.mark.parametrize("flow", ["data_sweep", "paper"])
def test_a_named_weights_file_that_is_missing_stops_the_flow_before_any_work(tmp_path, capsys, flow):
    import importlib
    main = importlib.import_module(f"flows.{flow}").main
    root = tmp_path / "data"
    with pytest.raises(SystemExit) as stop:
        main([f"data_root={root}", f"cnn.pretrained_weights={tmp_path}/alexnet.pth"])
    assert stop.value.code == 2
    assert f"error: cnn.pretrained_weights: {tmp_path}/alexnet.pth does not exist" in capsys.readouterr().err
    assert not root.exists()  # no stimuli, no MLflow store


def test_a_sigterm_stops_the_sweep_and_its_queued_trainings(data_root, tmp_path):
    """SIGTERM (ray job stop, systemd) during a sweep's first training: the flow ends at once with SIGTERM's
    status and its run KILLED; the trainings queued behind it never start. Before, leaving the thread pool
    ran every queued training to its end and recorded none of them."""
    import signal
    import subprocess
    import time
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    # 3 trainings, one at a time (each worker takes both CPUs), each long enough to be caught running
    args = [f"data_root={data_root}", *STIMULI, "cnn.networks=[lenet]", "cnn.sizes=[200]", "cnn.subsets=3",
            "cnn.lenet_size=32", "cnn.epochs=200", "cnn.min_steps=0", "cnn.warmup_steps=5", "cnn.batch_size=32",
            "cnn.cpus_per_worker=2", f"tracking.uri={uri}"]
    cfg = cfg_for(data_root, *args[1 + len(STIMULI):])
    trials = tcnn.plan(cfg)[0]
    folders = [tcnn.cnn_dir(cfg) / "ray" / f"{t.key}-{tcnn.train_digest(cfg, t, tcnn.train_spec(cfg, t), False)}"
               for t in trials]
    flow = Path(__file__).resolve().parents[1] / "flows" / "data_sweep.py"
    proc = subprocess.Popen([sys.executable, str(flow), *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 180
        while not any(f.exists() for f in folders) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        time.sleep(3)  # well inside the first training (200 epochs)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 128 + signal.SIGTERM
    assert sum(f.exists() for f in folders) == 1  # the queued two never started
    client = MlflowClient(uri)
    parent = client.search_runs([client.get_experiment_by_name("data_sweep").experiment_id])[0]
    assert parent.info.status == "KILLED"
    assert not any(tcnn.trial_paths(cfg, t, tcnn.trial_digest(cfg, t, tcnn.train_spec(cfg, t), False))[0].exists()
                   for t in trials)


def test_figure4_shows_every_point_however_low():
    """Its axis began at 40% whatever the results: a small training set's mean below it was not drawn."""
    from cnn.report import y_floor
    point = lambda acc, sd: {"test_acc_all": acc, "test_acc_all_sd": sd}  # noqa: E731
    assert y_floor([point(85.0, 2.0), point(55.0, 5.0)]) == 40.0
    assert y_floor([point(85.0, 2.0), point(40.0, 3.0)]) == 30.0  # its bar reaches 37
    assert y_floor([point(12.0, 0.0)]) == 10.0 and y_floor([point(3.0, 5.0)]) == 0.0
    assert y_floor([]) == 40.0
