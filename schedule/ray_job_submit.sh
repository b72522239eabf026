#!/usr/bin/env bash
# Submit the grid sweep to a running Ray cluster (run it from cron or CI on a schedule).
#   RAY_DASHBOARD=http://head:8265 DATA_ROOT=/shared/physcene schedule/ray_job_submit.sh [key=value ...]
# The data root must be storage every node shares; MLflow: pass tracking.uri=http://mlflow:5000.
# --working-dir ships this checkout as the job's working directory (conf/, ipe/, tasks/ import from
# it); the cluster's Python must already have the project's dependencies (pip install -e . there).
# Ray's heads ask for a token: give this machine the cluster's (RAY_AUTH_TOKEN, or ~/.ray/auth_token).
# tests/test_schedule.py runs this script against a local head.
set -euo pipefail
cd "$(dirname "$0")/.."
ray job submit --address "${RAY_DASHBOARD:?set RAY_DASHBOARD, e.g. http://head:8265}" --working-dir . \
  -- \
  python flows/grid_sweep.py profile=paper ray.address=auto data_root="${DATA_ROOT:?set DATA_ROOT}" \
  tracking.scheduled=true "$@"
