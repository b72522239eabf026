"""From the experiment's database to the human-response file the analyses read (docs/human_data.md).

The file is a CSV with the header `scene_id,n_responses,n_fall`: one row per image of the configured
datasets, in dataset and scene order, counting only participants who finished their group and
answered every catch trial correctly (n_responses may be 0 for a group nobody has done yet). Catch
trials are not in it. Beside it, `<name>.summary.json` says who was excluded and why (by session
number, not by platform id), and each group's progress. Both are written atomically, the summary
first; it names the CSV's sha256, so an export killed between the two leaves no CSV (a first export)
or a summary that the analyses see does not describe the file (tasks.responses).

For the operator, not the analyses: `codes` (beside the database) lists every finished session's
platform id, completion code, group and whether it counts, so that the platform's submissions can be
approved against it (an excluded participant gets a code too: the page does not say who failed).
"""
from __future__ import annotations

import csv
import hashlib
import io
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

from tasks import store
from tasks.human_design import Design
from tasks.human_protocol import count_responses, exclusion_reason
from tasks.human_store import ResponseStore
from tasks.responses import HEADER, summary_path


CODES_HEADER = ("participant_id", "completion_code", "group", "finished_utc", "status")


def export_responses(rs: ResponseStore, design: Design, responses: Path, wanted: int,
                     towers: dict[str, str] | None = None, codes: Path | None = None) -> dict:
    """Write the response CSV and its summary (and, given `codes`, the completion codes); returns the
    summary. `towers`: the digests of the sets shown (tasks.responses.tower_digests), which the analyses
    check the file against."""
    sessions = rs.sessions()
    # Recomputed from the answers themselves (not the flag stored at finish): the answers are the record.
    judged = [(s["order"], s["answers"], exclusion_reason(s["order"], s["answers"], design.catch_stable))
              for s in sessions]
    rows = count_responses(design.scene_ids, judged)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(HEADER)
    w.writerows(rows)
    text = out.getvalue()

    n_groups = len(design.groups)
    valid = Counter(s["group"] for s, (_, _, reason) in zip(sessions, judged) if reason is None)
    excluded = [{"session": s["session"], "group": s["group"], "reason": reason}
                for s, (_, _, reason) in zip(sessions, judged) if reason is not None]
    summary = {
        "responses_file": str(responses), "responses_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "design": design.digest, "towers": towers or {},
        "n_sessions": len(sessions), "n_valid": len(sessions) - len(excluded), "n_excluded": len(excluded),
        "excluded_by_kind": dict(Counter(e["reason"].split(":")[0] for e in excluded)),
        "excluded": excluded,
        "groups": [{"group": g, "valid": valid[g], "wanted": wanted} for g in range(n_groups)],
        "groups_complete": sum(valid[g] >= wanted for g in range(n_groups)), "n_groups": n_groups,
        "n_scenes": len(rows), "n_scenes_judged": sum(n > 0 for _, n, _ in rows),
    }
    # The summary first: an export killed between the two writes leaves a summary whose sha256 is not the
    # file's, which the analyses refuse (run the export again). The other order left a new file beside no
    # summary (a first export), taken as it is, unchecked against the towers shown.
    store.write_json(summary, summary_path(responses))
    store.write_text(text, responses)
    if codes is not None:
        store.write_text(_codes_csv(sessions, judged), codes)
    return summary


def _codes_csv(sessions: list[dict], judged: list) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CODES_HEADER)
    for s, (_, _, reason) in zip(sessions, judged):
        if s["completion_code"]:
            when = datetime.fromtimestamp(s["finished_at"], timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
            w.writerow([s["participant_id"], s["completion_code"], s["group"], when,
                        "valid" if reason is None else f"excluded: {reason}"])
    return out.getvalue()


