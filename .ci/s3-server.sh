#!/usr/bin/env bash
# Starts an S3-compatible server on 127.0.0.1 for the registry's S3 tests, installing it if
# missing, and prints its endpoint (the tests read it from OFVL_TEST_S3_ENDPOINT, default
# http://127.0.0.1:9000). Idempotent: if a server already answers there, it is reused.
#
# The server is moto's (a Python package): it installs from PyPI in seconds with no compile,
# keeps everything in memory (each test makes its own bucket; nothing to clean up), accepts
# any credentials, and implements the conditional PUT (If-None-Match: *) that the blob store
# uses to detect a blob that is already stored. garage would be a real distributed store
# but needs a long Rust build and a cluster layout set-up; s3s-fs is experimental.
set -euo pipefail

port="${OFVL_S3_PORT:-9000}"
endpoint="http://127.0.0.1:${port}"
log="${OFVL_S3_LOG:-${TMPDIR:-/tmp}/ofvl-s3-server.log}"

# Bash's /dev/tcp: no curl needed. moto listens only once it can serve.
answers() { (exec 3<>"/dev/tcp/127.0.0.1/${port}") 2>/dev/null; }

if ! answers; then
    if ! python3 -c 'import moto.server, flask, flask_cors' 2>/dev/null; then
        python3 -m pip install --quiet 'moto[server]' >&2
    fi
    # setsid: the server outlives this script and the shell that ran it.
    setsid nohup python3 -m moto.server -H 127.0.0.1 -p "$port" >"$log" 2>&1 </dev/null &
    for _ in $(seq 1 100); do
        answers && break
        sleep 0.2
    done
    if ! answers; then
        echo "S3 server did not answer at $endpoint; log: $log" >&2
        tail -n 20 "$log" >&2 || true
        exit 1
    fi
fi
echo "$endpoint"
