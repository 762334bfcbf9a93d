#!/usr/bin/env bash
# Installs the headless browser the dashboard test drives (Debian's chromium) if it is
# missing. Idempotent; needs root (CI runs on a fresh machine as root).
set -euo pipefail

if [ -x /usr/bin/chromium ]; then
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >&2
apt-get install -y -qq --no-install-recommends chromium >&2
/usr/bin/chromium --version >&2
