"""The human-response file: written by `flows/human_experiment.py export`, read by the analyses.

Format (docs/human_data.md): CSV with the header `scene_id,n_responses,n_fall`, one row per scene:
how many valid participants judged the scene, and how many of them said it will fall. A scene
listed twice, a count that is not a whole number, or n_fall outside 0..n_responses is an error.
"""
from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

from conf import Config, ConfigError

HEADER = ("scene_id", "n_responses", "n_fall")


def summary_path(responses: Path) -> Path:
    """The export's summary beside the response file (sessions, exclusions, the towers judged)."""
    responses = Path(responses)
    return responses.with_name(responses.stem + ".summary.json")


def tower_digests(cfg: Config, names) -> dict[str, str]:
    """What the towers of each named set depend on: the seed, the world and the set's recipe. Not how they
    are rendered (a model may see them at another size), nor the set's size (scenes are seeded by index)."""
    from tasks.stimuli import dataset_specs, towers_recipe
    from tasks.store import recipe_digest
    specs = dataset_specs(cfg)
    return {n: recipe_digest(towers_recipe(cfg, specs[n])) for n in names if n in specs}


def responses_path(cfg: Config) -> Path:
    return Path(cfg.human.responses) if cfg.human.responses else Path(cfg.data_root) / "human" / "human_responses.csv"


def read_responses(path: Path) -> list[tuple[str, int, int]]:
    """The file as (scene_id, n_responses, n_fall) rows, checked."""
    with open(path, newline="", encoding="utf-8-sig") as f:  # -sig: a spreadsheet's byte-order mark is no header
        reader = csv.reader(f)
        header = tuple(next(reader, ()))
        if header != HEADER:
            raise ValueError(f"{path}: header must be {','.join(HEADER)}, got {','.join(header)}")
        rows, seen = [], set()
        for line, row in enumerate(reader, start=2):
            if len(row) != 3:
                raise ValueError(f"{path} line {line}: expected 3 fields ({','.join(HEADER)}), got {len(row)}")
            sid, n, k = row
            try:
                n, k = int(n), int(k)
            except ValueError:
                raise ValueError(f"{path} line {line}: n_responses and n_fall must be whole numbers") from None
            if not 0 <= k <= n:
                raise ValueError(f"{path} line {line}: need 0 <= n_fall <= n_responses, got {n}, {k}")
            if sid in seen:
                raise ValueError(f"{path} line {line}: scene {sid!r} appears twice")
            seen.add(sid)
            rows.append((sid, n, k))
    return rows


def human_fall_proportions(cfg: Config) -> tuple[dict[str, float] | None, Path]:
    """scene_id -> fraction of valid responses judging 'fall' (scenes nobody judged left out), or None
    when no human-response file exists: then no human figure is shown at all."""
    path = responses_path(cfg)
    if not path.exists():
        if cfg.human.responses:
            raise FileNotFoundError(f"human.responses: {path} does not exist")
        return None, path
    return {sid: k / n for sid, n, k in read_responses(path) if n}, path


def check_responses(cfg: Config) -> None:
    """For parse_cli: the configured human-response file exists and reads, else a ConfigError naming
    human.responses, before Ray, MLflow or any stage starts."""
    try:
        human, path = human_fall_proportions(cfg)
    except (OSError, ValueError) as e:  # UnicodeDecodeError is a ValueError
        why = str(e).removeprefix("human.responses: ")
        raise ConfigError(f"human.responses: {why} (expected a CSV with the header {','.join(HEADER)}; "
                          f"'' reads DATA_ROOT/human/human_responses.csv if it exists)") from None
    if human:
        # scene ids are '<dataset>-<index>': a file of other ids (another project, a typo) would leave every
        # human figure blank, silently
        from ipe.scenes import scene_id
        from tasks.stimuli import dataset_specs
        ours = {scene_id(spec.name, i) for spec in dataset_specs(cfg).values() if spec.name != "train"
                for i in range(spec.n_scenes)}
        if not ours & human.keys():
            raise ConfigError(f"human.responses: none of the {len(human)} judged scene ids in {path} (e.g. "
                              f"{next(iter(human))!r}) is a scene of this config's test sets "
                              f"(e.g. {scene_id('test', 0)!r})")
        _check_same_towers(cfg, path)


def _check_same_towers(cfg: Config, path: Path) -> None:
    """An exported file's summary names the towers its participants judged (tower_digests). Scene ids are
    '<set>-<index>' under any seed, so judgments made under another seed or world would otherwise be set
    beside our models' predictions for other towers. A file without that summary (written by hand, or by
    an earlier export) is taken as it is."""
    summary = summary_path(path)
    if not summary.exists():
        return
    try:
        meta = json.loads(summary.read_text())
        saw = meta.get("towers") or {}
    except (OSError, ValueError, AttributeError):
        raise ConfigError(f"human.responses: {summary} beside it is not the export's JSON summary") from None
    sha = meta.get("responses_sha256")
    # of the text with '\n' line ends, as the export hashed it: a copy with '\r\n' is the same file
    if sha and sha != hashlib.sha256(path.read_bytes().replace(b"\r\n", b"\n")).hexdigest():
        raise ConfigError(f"human.responses: {summary} beside it describes another version of {path.name} (an "
                          f"export that did not finish, or the file was edited): run the export again, or "
                          f"remove the summary to take the file as it is")
    ours = tower_digests(cfg, saw)
    for name, digest in saw.items():
        if name in ours and ours[name] != digest:
            raise ConfigError(f"human.responses: {path} holds judgments of other towers of {name!r}: its "
                              f"summary names towers {digest}, this config makes {ours[name]} (the seed, the "
                              f"world settings or the set's recipe differ from the experiment's; the boundary sets' "
                              f"recipe changed on 2026-12-15 and 2026-12-19)")
