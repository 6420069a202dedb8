#!/usr/bin/env bash
# Makes the venv of the Spot side (tools/requirements-spot.txt: the Spot SDK, pinned) at
# VENV (default: $SPOT_VENV, else ~/.venvs/lastmeter-spot), outside the repository, and prints its
# path. On a fresh Debian bookworm as root it first installs python3-venv and openssl (the
# fake Spot makes its loopback TLS certificate with openssl). Then:
#   VENV/bin/python -m unittest discover -s tools/tests
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${1:-${SPOT_VENV:-$HOME/.venvs/lastmeter-spot}}"
case "$(cd "$(dirname "$venv")" 2>/dev/null && pwd)/" in
  "$(dirname "$here")"/*) echo "error: $venv is inside the repository; make the venv elsewhere" >&2; exit 1 ;;
esac
missing=()
python3 -c 'import ensurepip, venv' 2>/dev/null || missing+=(python3-venv)
command -v openssl >/dev/null || missing+=(openssl)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "error: missing ${missing[*]}: install them (apt-get install ${missing[*]})" >&2
    exit 1
  fi
fi
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install --disable-pip-version-check --quiet -r "$here/requirements-spot.txt"
echo "$venv"
