import pytest

from conf import config_from_argv
from tasks.responses import human_fall_proportions, read_responses


def write(tmp_path, text):
    p = tmp_path / "h.csv"
    p.write_text(text)
    return p


def test_reads_counts_and_proportions(tmp_path):
    p = write(tmp_path, "scene_id,n_responses,n_fall\ntest-000000,4,1\ntest-000001,0,0\n")
    assert read_responses(p) == [("test-000000", 4, 1), ("test-000001", 0, 0)]
    cfg = config_from_argv([f"data_root={tmp_path}", f"human.responses={p}"])
    props, path = human_fall_proportions(cfg)
    assert props == {"test-000000": 0.25} and path == p  # unjudged scenes carry no proportion
    # saved by a spreadsheet, with a UTF-8 byte-order mark before the header
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert read_responses(bom) == read_responses(p)


@pytest.mark.parametrize("text, words", [
    ("id,n,k\n", "header must be scene_id,n_responses,n_fall"),
    ("scene_id,n_responses,n_fall\na,3,4\n", "line 2: need 0 <= n_fall <= n_responses"),
    ("scene_id,n_responses,n_fall\na,3,x\n", "line 2: n_responses and n_fall must be whole numbers"),
    ("scene_id,n_responses,n_fall\na,3,1\na,2,1\n", "line 3: scene 'a' appears twice"),
    ("scene_id,n_responses,n_fall\na,3\n", "line 2: expected 3 fields"),
])
def test_bad_files_get_a_clear_error(tmp_path, text, words):
    with pytest.raises(ValueError, match=words):
        read_responses(write(tmp_path, text))


def test_no_file_means_no_human_data_unless_one_was_named(tmp_path):
    assert human_fall_proportions(config_from_argv([f"data_root={tmp_path}"]))[0] is None
    with pytest.raises(FileNotFoundError, match="human.responses"):
        human_fall_proportions(config_from_argv([f"data_root={tmp_path}", f"human.responses={tmp_path}/no.csv"]))


@pytest.mark.parametrize("flow", ["boundary", "transfer", "paper"])
def test_the_analysis_flows_check_the_file_before_any_work(tmp_path, capsys, flow):
    """A malformed file stops the flow at its command line (exit 2, the key and the line named), before
    Ray, MLflow or any stage: nothing is written under the data root."""
    import importlib
    main = importlib.import_module(f"flows.{flow}").main
    root = tmp_path / "data"
    bad = write(tmp_path, "scene_id,n_responses,n_fall\ntest-000000,3,4\n")
    with pytest.raises(SystemExit) as stop:
        main([f"data_root={root}", f"human.responses={bad}"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert f"error: human.responses: {bad} line 2: need 0 <= n_fall <= n_responses" in err
    assert not root.exists()


def test_an_export_of_other_images_is_refused(tmp_path):
    """The export's summary names the towers shown; the same scene ids under another seed are other
    towers, so such a file stops the analysis at its command line; another rendering of the same towers
    is fine. Without a summary the file is taken as it is."""
    import json

    from conf import ConfigError
    from tasks.responses import check_responses, tower_digests, summary_path
    p = write(tmp_path, "scene_id,n_responses,n_fall\ntest-000000,4,1\n")
    cfg = config_from_argv([f"data_root={tmp_path}", f"human.responses={p}"])
    check_responses(cfg)  # no summary: a file made by hand
    shown = config_from_argv([f"data_root={tmp_path}", f"human.responses={p}", "seed=7"])
    assert tower_digests(shown, ["test"]) != tower_digests(cfg, ["test"])
    summary_path(p).write_text(json.dumps({"design": "x", "towers": tower_digests(shown, ["test"])}))
    check_responses(shown)
    check_responses(config_from_argv([f"data_root={tmp_path}", f"human.responses={p}", "seed=7",
                                      "render.image_size=64", "stimuli.chunk_size=10"]))
    with pytest.raises(ConfigError, match="human.responses: .* holds judgments of other towers of 'test'"):
        check_responses(cfg)


def test_a_summary_of_another_version_of_the_file_is_refused(tmp_path):
    """The export writes the summary with the CSV's sha256, then the CSV: a kill between the two (or an
    edit of the CSV) leaves a summary that does not describe the file, which the analyses refuse."""
    import hashlib
    import json

    from conf import ConfigError
    from tasks.responses import check_responses, tower_digests, summary_path
    p = write(tmp_path, "scene_id,n_responses,n_fall\ntest-000000,4,1\n")
    cfg = config_from_argv([f"data_root={tmp_path}", f"human.responses={p}"])
    towers = tower_digests(cfg, ["test"])
    summary_path(p).write_text(json.dumps({"towers": towers,
                                           "responses_sha256": hashlib.sha256(p.read_bytes()).hexdigest()}))
    check_responses(cfg)
    p.write_text("scene_id,n_responses,n_fall\ntest-000000,5,1\n")
    with pytest.raises(ConfigError, match="describes another version of .*: run the export again"):
        check_responses(cfg)
