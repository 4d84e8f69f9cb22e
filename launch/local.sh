#!/usr/bin/env bash
# launch/local.sh N SCRIPT [ARGS...]: start N robots on this machine (see launch/README.md).
N="${1:?usage: launch/local.sh N SCRIPT [ARGS...]}"; shift
exec cocol-dist run --robots "$N" "$@"
