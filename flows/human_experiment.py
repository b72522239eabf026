"""The behavioural experiment (Zhang et al. 2016, "Behavioral Experiments"): serve it, then export it.

Usage:
    python flows/human_experiment.py serve                        # http://127.0.0.1:8016/, laptop profile
    python flows/human_experiment.py serve profile=paper human.host=0.0.0.0 human.port=8080
    python flows/human_experiment.py export                       # -> DATA_ROOT/human/human_responses.csv
    python flows/human_experiment.py --help                       # every key (see [human])

The test images (human.datasets: by default every set the paper's participants judged) are cut at
random (seeded) into groups of human.group_size with 2 + 2 easy catch trials each; each participant
judges one group. Every answer is committed to DATA_ROOT/human/responses.sqlite before it is
acknowledged. The admin page (progress per group) is at /admin?token=..., printed at startup. Send
participants to /?workerId=ID (or ?PROLIFIC_PID=ID) and they get a completion code at the end.
`export` writes the human-response CSV (scene_id,n_responses,n_fall; valid participants only) and a
.summary.json of exclusions, and beside the database each finished participant's completion code and
whether they count (<db name without its extension>.codes.csv, to approve submissions by); format in docs/human_data.md. Stimuli are made first if missing (flows/make_stimuli.py).
"""
import secrets
import sys

from conf import ConfigError
from conf.cli import checked, help_if_asked, parse_cli

if __name__ == "__main__":  # --help: answered before the imports below load Ray
    help_if_asked(sys.argv[1:], __doc__)

from tasks.human_design import (build_design, check_database, check_datasets, codes_path, db_path,  # noqa: E402
                                load_images)
from tasks.preflight import check_listen, check_sqlite, check_writable, preflight  # noqa: E402
from tasks.responses import responses_path  # noqa: E402
from tasks.stimuli import ensure_datasets  # noqa: E402

COMMANDS = ("serve", "export")


def _setup(cfg):
    try:
        return build_design(cfg)
    except FileNotFoundError:  # stimuli not made yet: make them (Ray only when there is work)
        from tasks.runtime import init_ray
        checked(init_ray, cfg.ray)
        ensure_datasets(cfg, list(cfg.human.datasets))
        return build_design(cfg)


def check_inputs(cfg, command: str):
    check_datasets(cfg)
    preflight(cfg, cfg.human.datasets, tracking=False)
    check_writable("human.db", db_path(cfg))
    check_sqlite("human.db", db_path(cfg))
    check_database(cfg)  # made for this design: before the stimuli are rendered
    if command == "serve":
        check_listen(cfg.human.host, cfg.human.port)
    if command == "export":  # only export writes it (serve never opens it, the analyses read it)
        check_writable("human.responses", responses_path(cfg))
        check_writable("human.db", codes_path(cfg))  # the completion codes go beside the database
        if not db_path(cfg).is_file():  # else a mistyped path would export an empty database over the real file
            raise ConfigError(f"human.db: no response database at {db_path(cfg)}: export reads what serve "
                              f"collected; give the human.db= (or data_root=) that serve used")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv.pop(0) if argv and argv[0] in COMMANDS else None
    help_if_asked(argv, __doc__)
    if command is None:
        first = argv[0] if argv and "=" not in argv[0] else None
        why = f"{first!r} is not a command: choose" if first else "name a command first:"
        print(f"error: {why} {' or '.join(COMMANDS)} (see --help)", file=sys.stderr)
        raise SystemExit(2)
    cfg = parse_cli(argv, __doc__, lambda c: check_inputs(c, command))
    from tasks.human_store import ResponseStore
    design = _setup(cfg)
    # a database made for another design: exit 2 naming human.db (the stimuli, if just made, stay valid)
    rs = checked(ResponseStore, db_path(cfg), design, cfg.seed, cfg.human.session_timeout_min * 60)
    try:
        if command == "export":
            from tasks.human_export import export_responses
            from tasks.responses import tower_digests
            s = export_responses(rs, design, responses_path(cfg), cfg.human.responses_per_group,
                                 tower_digests(cfg, cfg.human.datasets), codes_path(cfg))
            print(f"{s['n_valid']} valid of {s['n_sessions']} sessions ({s['n_excluded']} excluded: "
                  f"{s['excluded_by_kind'] or 'none'}); {s['n_scenes_judged']} of {s['n_scenes']} scenes judged; "
                  f"{s['groups_complete']} of {s['n_groups']} groups complete")
            print(f"wrote {responses_path(cfg)}")
            print(f"completion codes (platform ids: keep them apart from the data): {codes_path(cfg)}")
            return s
        from tasks.human_app import make_app, make_server
        token = cfg.human.admin_token or secrets.token_urlsafe(16)
        app = make_app(rs, load_images(cfg, design), cfg.human.responses_per_group, token)
        base = f"http://{cfg.human.host}:{cfg.human.port}"
        print(f"{len(design.groups)} groups of {cfg.human.group_size} images + {2 * cfg.human.catch_per_kind} "
              f"catch trials; {cfg.human.responses_per_group} valid responses wanted per group")
        print(f"answers: {db_path(cfg)}")
        print(f"participants: {base}/?workerId=ID")
        print(f"admin:        {base}/admin?token={token}", flush=True)
        try:
            make_server(app, cfg.human.host, cfg.human.port).run()
        except KeyboardInterrupt:  # Ctrl-C: uvicorn has shut down and re-raises it; every answer is committed
            print(f"stopped; the answers are in {db_path(cfg)}")
    finally:
        rs.close()


if __name__ == "__main__":
    main(sys.argv[1:])
