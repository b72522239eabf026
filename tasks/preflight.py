"""Checks every flow makes on what its config points at, before Ray, MLflow or any stage starts.

Each raises a ConfigError naming the setting (parse_cli turns it into one `error:` line and exit 2):
a data root that cannot be a folder, a published-results file that is missing or unreadable, a
tracking server nobody answers (MLflow alone retries such a URI for minutes), and stimulus folders
that another configuration made (ensure_datasets would refuse them only once the flow was running).
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import sqlite3
import tempfile
import urllib.request
from pathlib import Path
from urllib.parse import quote, urlparse

from conf import Config, ConfigError

CONNECT_TIMEOUT_S = 5.0


def refused(host: str, port: int) -> str | None:
    """Why host:port takes no TCP connection within CONNECT_TIMEOUT_S ('host:port: reason'), or None."""
    try:
        socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        return f"{host}:{port}: {e.strerror or e}"
    return None


def check_writable(key: str, path: Path, folder: bool = False) -> None:
    """`path` (a file, or a folder) can be created or written: nothing in its way that is not a folder,
    and its first existing folder writable."""
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise ConfigError(f"{key}: {path} exists and is not a folder")
    if not folder and path.is_dir():
        raise ConfigError(f"{key}: {path} is a folder, expected a file path")
    parent = path if folder else path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"{key}: {path} cannot be created: {parent} is a file, not a folder")
    try:  # a real attempt, which os.access is not for root; O_TMPFILE on Linux: no name ever appears
        tempfile.TemporaryFile(dir=parent).close()
    except OSError as e:
        raise ConfigError(f"{key}: {path} cannot be created: {parent} is not writable ({e.strerror})") from None


def check_sqlite(key: str, path: Path, what: str = "the response database serve made") -> None:
    """An existing file at `path` is a SQLite database (an empty file is one too): sqlite3 would open
    anything and fail at the first query, after the stimuli are made."""
    path = Path(path)
    if path.is_file() and path.stat().st_size:
        with path.open("rb") as f:
            if f.read(16) != b"SQLite format 3\x00":
                raise ConfigError(f"{key}: {path} is not a SQLite database; give {what} (or a new path)")


def read_sqlite(path: Path, query: str) -> list[tuple]:
    """The rows of one SELECT on an existing SQLite file (mode=rw: never creates it). Not mode=ro: a
    read-only connection to a database in WAL mode (the experiment's) creates its -wal and -shm files and
    cannot remove them; a read-write one removes them when it is the last to close, after checkpointing
    the WAL into the file as any SQLite connection does (the content stays; the bytes may not)."""
    with contextlib.closing(sqlite3.connect(f"file:{quote(str(Path(path).resolve()))}?mode=rw", uri=True)) as db:
        return db.execute(query).fetchall()


def sqlite_tables(path: Path) -> set[str]:
    """The tables of an existing SQLite file."""
    return {name for (name,) in read_sqlite(path, "SELECT name FROM sqlite_master WHERE type='table'")}


def check_mlflow_sqlite(key: str, path: Path) -> None:
    """An existing file is an MLflow store (Alembic's version table) or an empty database: MLflow adds its
    tables to any SQLite file it is given (an audit's run wrote 71 of them into the experiment's
    responses.sqlite), and a file that is no database failed with a traceback once Ray had started."""
    path = Path(path)
    check_sqlite(key, path, "an MLflow SQLite store")
    if path.is_file() and path.stat().st_size:
        try:
            tables = sqlite_tables(path)
        except sqlite3.Error as e:  # locked, unreadable, damaged: named, not a traceback
            raise ConfigError(f"{key}: cannot read {path} ({e})") from None
        if tables and "alembic_version" not in tables:
            raise ConfigError(f"{key}: {path} is a SQLite database but not an MLflow store (its tables: "
                              f"{', '.join(sorted(tables)[:5])}{', ...' if len(tables) > 5 else ''}); MLflow would "
                              "write its own tables into it: give another path")


def check_listen(host: str, port: int) -> None:
    """A server can listen on host:port now (human.host, human.port): a name this machine resolves to
    one of its own addresses, and a port no one holds."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as e:
        raise ConfigError(f"human.host: cannot resolve {host!r} ({e.strerror}); give an address of this "
                          "machine, e.g. 127.0.0.1 or 0.0.0.0 (every interface)") from None
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
        try:
            s.bind(addr)
        except OSError as e:
            raise ConfigError(f"human.host, human.port: cannot listen on {host}:{port} ({e.strerror}); choose "
                              "a free human.port, or a human.host of this machine") from None


def check_published() -> None:
    """PUBLISHED_RESULTS, when set, names a readable JSON file with the paper's three tables."""
    from tasks.tables import PUBLISHED
    name = os.environ.get("PUBLISHED_RESULTS")
    if not name:
        return
    hint = f" (unset PUBLISHED_RESULTS to use {PUBLISHED})"
    try:
        data = json.loads(Path(name).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"PUBLISHED_RESULTS: {name} cannot be read as JSON: {e}{hint}") from None
    missing = [k for k in ("table1_ipe_grid", "table2_asymmetry", "table3_transfer")
               if not isinstance(data, dict) or k not in data]
    if missing:
        raise ConfigError(f"PUBLISHED_RESULTS: {name} lacks {', '.join(missing)}{hint}")
    why = _published_shape(data)  # else a misshapen table fails after the vision, as an IndexError
    if why:
        raise ConfigError(f"PUBLISHED_RESULTS: {name}: {why}{hint}")


def _numbers(xs) -> bool:
    return isinstance(xs, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs)


def _published_shape(data: dict) -> str | None:
    """What is misshapen in the paper's tables as the reports read them, or None."""
    t1 = data["table1_ipe_grid"]
    if not isinstance(t1, dict) or not _numbers(t1.get("sigma")) or not _numbers(t1.get("phi")):
        return "table1_ipe_grid needs lists of numbers sigma and phi"
    for key in ("accuracy", "human_correlation_lower_bound"):
        grid = t1.get(key)
        if not (isinstance(grid, list) and len(grid) == len(t1["sigma"])
                and all(_numbers(row) and len(row) == len(t1["phi"]) for row in grid)):
            return (f"table1_ipe_grid.{key} must be {len(t1['sigma'])} rows (one per sigma) of "
                    f"{len(t1['phi'])} numbers (one per phi)")
    for table in ("table2_asymmetry", "table3_transfer"):
        t = data[table]
        columns, rows = (t.get("columns"), t.get("rows")) if isinstance(t, dict) else (None, None)
        if not isinstance(columns, list) or not isinstance(rows, dict):
            return f"{table} needs a list 'columns' and a mapping 'rows'"
        bad = next((k for k, v in rows.items() if not (_numbers(v) and len(v) == len(columns))), None)
        if bad is not None:
            return f"{table}.rows.{bad} must be {len(columns)} numbers, one per column {columns}"
    return None


def check_tracking(cfg: Config) -> None:
    """An http(s) tracking URI takes a TCP connection; a local SQLite store's folder can be written."""
    from tasks.tracking import tracking_uri
    uri = tracking_uri(cfg)
    key = "tracking.uri" if cfg.tracking.uri else "MLFLOW_TRACKING_URI" if os.environ.get("MLFLOW_TRACKING_URI") \
        else "data_root"
    u = urlparse(uri)
    if u.scheme in ("http", "https"):
        try:
            port = u.port or (443 if u.scheme == "https" else 80)
        except ValueError as e:
            raise ConfigError(f"{key}={uri}: {e}") from None
        if not u.hostname:
            raise ConfigError(f"{key}={uri}: no host")
        if urllib.request.getproxies().get(u.scheme) and not urllib.request.proxy_bypass(u.hostname):
            return  # reached through a proxy (as MLflow's requests does): not ours to test directly
        why = refused(u.hostname, port)
        if why:
            raise ConfigError(f"{key}={uri}: no MLflow server answered ({why}); "
                              "leave tracking.uri empty for a local store under data_root")
    elif u.scheme == "sqlite" and u.path not in ("", "/", "/:memory:"):
        check_writable(key, Path(u.path[1:]))  # sqlite:///rel.db, sqlite:////abs.db
        check_mlflow_sqlite(key, Path(u.path[1:]))
    elif u.scheme in ("", "file") and not _env_true("MLFLOW_ALLOW_FILE_STORE"):
        # MLflow 3.x keeps its folder store in maintenance mode and raises on it, after Ray has started
        raise ConfigError(f"{key}={uri}: MLflow refuses a folder store unless MLFLOW_ALLOW_FILE_STORE=true; "
                          "give sqlite:///PATH/mlflow.db (or leave tracking.uri empty for one under data_root)")
    elif u.scheme.split("+")[0] in ("postgresql", "mysql", "mssql"):
        import sqlalchemy
        try:  # loads the dialect and imports its driver; connects to nothing
            sqlalchemy.create_engine(uri)
        except (ImportError, sqlalchemy.exc.ArgumentError) as e:
            raise ConfigError(f"{key}={uri}: this database's driver cannot be loaded ({e}); pip install the "
                              "driver (psycopg2 for postgresql+psycopg2://, pymysql for mysql+pymysql://)") from None


def _env_true(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("true", "1")


def check_cameras(cfg: Config, datasets) -> None:
    """The camera settings can render the sets: a stimulus camera sees the tallest tower of `datasets`
    whole (sample_camera gives up after 100 draws, inside a Ray task), the IPE's fixed views see it, and
    the painted field has every eye inside it (ipe/render.py). A straight stack is the easiest tower;
    if it cannot be framed, no tower can."""
    import numpy as np

    from ipe.camera import blocks_in_view, fixed_views, sample_camera
    from ipe.render import FIELD_HALF
    from tasks.stimuli import camera_distribution, dataset_specs
    specs = dataset_specs(cfg)
    sets = [specs[n] for n in datasets if n in specs]
    if not sets:
        return
    r, size, dist = cfg.render, cfg.world.block_size, camera_distribution(cfg)
    n = max(s.n_blocks for s in sets)
    stack = (np.zeros(n), np.zeros(n))
    try:
        sample_camera(np.random.default_rng(0), *stack, dist, size)
    except RuntimeError:
        raise ConfigError(f"render.fov_deg ({r.fov_deg:g}), render.cam_r_mean ({r.cam_r_mean:g}), render.cam_z_mean "
                          f"({r.cam_z_mean:g}): no camera of this distribution sees a straight {n}-block tower "
                          f"whole; widen the field of view or move the camera back") from None
    if any(s.with_views for s in sets) and not all(blocks_in_view(*stack, v, size)
                                                    for v in fixed_views(r.view_step_deg, dist)):
        raise ConfigError(f"render.cam_r_mean ({r.cam_r_mean:g}), render.cam_z_mean ({r.cam_z_mean:g}): the IPE's "
                          f"fixed views do not see a straight {n}-block tower whole")
    if not r.shadows:  # the painted field (the default) is drawn from inside it
        far = r.cam_r_mean + 4 * r.cam_r_sd
        if far >= FIELD_HALF or r.cam_z_mean - 4 * r.cam_z_sd <= 0:
            raise ConfigError(f"render.cam_r_mean, render.cam_r_sd, render.cam_z_mean, render.cam_z_sd: cameras "
                              f"reach {far:g} m out and {r.cam_z_mean - 4 * r.cam_z_sd:g} m up (4 sd), but the "
                              f"painted field needs every eye inside its {FIELD_HALF:g} m half-width and above "
                              f"the floor (render.shadows=true draws the field instead)")


def preflight(cfg: Config, datasets=(), tracking: bool = True) -> None:
    """The data root, the stimulus folders of `datasets` (those that exist) against this config, the
    camera settings for them, and for a flow that reports (`tracking`) the published results and the
    MLflow store."""
    from tasks.stimuli import check_stimulus_folders
    check_writable("data_root", Path(cfg.data_root), folder=True)
    check_stimulus_folders(cfg, list(datasets))
    check_cameras(cfg, list(datasets))
    if tracking:
        check_published()
        check_tracking(cfg)
