#!/usr/bin/env bash
# Submit the grid sweep to a running Ray cluster (run it from cron or CI on a schedule).
#   RAY_DASHBOARD=http://head:8265 DATA_ROOT=/shared/physcene schedule/ray_job_submit.sh [key=value ...]
# The data root must be storage every node shares; MLflow: pass tracking.uri=http://mlflow:5000.
# --working-dir ships this checkout as the job's working directory (conf/, ipe/, tasks/ import from
# it); the cluster's Python must already have the project's dependencies (pip install -e . there).
# Ray's heads ask for a token: give this machine the cluster's (RAY_AUTH_TOKEN, or ~/.ray/auth_token).
# Ray uploads the working directory without .git, so the checkout's commit and whether it had changes
# travel as PHYSCENE_GIT_COMMIT/PHYSCENE_GIT_DIRTY, which the run's MLflow tags then record.
# The checkout's .venv/bin/ray is used when there is one (cron's PATH has no venv); RAY_BIN overrides.
# tests/test_schedule.py runs this script against a local head.
set -euo pipefail
cd "$(dirname "$0")/.."
ray_bin="${RAY_BIN:-.venv/bin/ray}"
[ -x "$ray_bin" ] || ray_bin=ray
commit="$(git rev-parse HEAD 2>/dev/null || echo unknown)"
if [ "$commit" = unknown ]; then dirty=unknown
elif [ -n "$(git status --porcelain)" ]; then dirty=true
else dirty=false
fi
"$ray_bin" job submit --address "${RAY_DASHBOARD:?set RAY_DASHBOARD, e.g. http://head:8265}" --working-dir . \
  --runtime-env-json "{\"env_vars\": {\"PHYSCENE_GIT_COMMIT\": \"$commit\", \"PHYSCENE_GIT_DIRTY\": \"$dirty\"}}" \
  -- \
  python flows/grid_sweep.py profile=paper ray.address=auto data_root="${DATA_ROOT:?set DATA_ROOT}" \
  tracking.scheduled=true "$@"
