#!/usr/bin/env bash
# Regenerates the bundled sample trials (fixed seeds; needs the [sim] extra). Run from anywhere.
set -euo pipefail
cd "$(dirname "$0")"
grf-audit simulate walk_healthy.mcap --duration 10.6 --seed 1
grf-audit simulate walk_ft_right_bias.mcap --duration 10.6 --seed 2 --fault "ft_right.fz:bias:+90@4.0"
