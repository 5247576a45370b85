#!/bin/sh
# Publish the paper grid's finished runs into the repository and rebuild what is made from them:
# the small files of every sealed run (scripts/publish_runs.py), the report, the claims matrix
# on the results page, and the per-task tables and SER's targets to paste where the page needs
# prose around them. Run from the checkout, while the grid may still be running.
#
#     sh scripts/publish_grid.sh [/work/grid/paper] [results/paper]
set -eu
SRC=${1:-/work/grid/paper}
DST=${2:-results/paper}
PY=${PYTHON:-.venv/bin/python}
export OMP_NUM_THREADS=1 MUJOCO_GL=egl
"$PY" scripts/publish_runs.py "$SRC" "$DST"
"$PY" -m safectrl report "$DST"
"$PY" scripts/results_table.py "$DST" --matrix --update docs/results.md
"$PY" scripts/results_table.py "$DST" > "${TMPDIR:-/tmp}/results_tables.md"
"$PY" scripts/ser_targets.py "$DST" > "${TMPDIR:-/tmp}/ser_targets.md"
echo "publish_grid: per-task tables in ${TMPDIR:-/tmp}/results_tables.md, SER's targets in ${TMPDIR:-/tmp}/ser_targets.md"
