#!/bin/sh
# Publish the paper grid's finished runs into the repository and rebuild what is made from them:
# the small files of every sealed run (scripts/publish_runs.py), the report, the claims matrix
# on the results page, and the per-task tables and SER's targets to paste where the page needs
# prose around them. Run from the checkout, while the grid may still be running.
#
#     sh scripts/publish_grid.sh GRID [results/paper] > tables.md
#
# GRID: the grid's working folder (the --out of its compare). The per-task tables and SER's
# targets go to stdout; what publishing and the report say goes to stderr.
set -eu
if [ $# -lt 1 ]; then
    echo "usage: sh scripts/publish_grid.sh GRID [DEST]   (GRID: the grid's folder; DEST: results/paper)" >&2
    exit 2
fi
SRC=$1
DST=${2:-results/paper}
PY=${PYTHON:-.venv/bin/python}
export OMP_NUM_THREADS=1 MUJOCO_GL=egl
"$PY" scripts/publish_runs.py "$SRC" "$DST" >&2
"$PY" -m safectrl report "$DST" >&2
"$PY" scripts/results_table.py "$DST" --matrix --update docs/results.md >&2
"$PY" scripts/results_table.py "$DST"
echo
"$PY" scripts/ser_targets.py "$DST"
