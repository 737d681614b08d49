#!/usr/bin/env bash
# Regenerate the population prior shipped with the package (modeling/data/population_prior.json)
# from the published MotionScaling 2-D tables; tests/modeling/test_population.py checks it matches.
set -euo pipefail
cd "$(dirname "$0")/.."
shared="${1:-../shared}"
trials="$(mktemp --suffix=.csv)"
trap 'rm -f "$trials"' EXIT
.venv/bin/telescale import motionscaling-tables "$shared/data/motionscaling/2d" --out "$trials"
.venv/bin/telescale prior fit "$trials" --metric wp --w 0.5 --task cursor2d \
    --source "published MotionScaling 2D data" --out modeling/data/population_prior.json
