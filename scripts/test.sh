#!/usr/bin/env bash
# Sets up the environment (scripts/setup.sh) and runs the whole test suite against the local Redis.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if ! redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1; then
  echo "Redis is not answering on 127.0.0.1:6379: starting it"
  mkdir -p /var/lib/redis /var/log/redis
  redis-server --daemonize yes --bind 127.0.0.1 -::1 --port 6379 --save "" --appendonly no \
    --dir /var/lib/redis --logfile /var/log/redis/ci.log
  for _ in $(seq 50); do redis-cli ping >/dev/null 2>&1 && break; sleep 0.2; done
fi
# The browser test plays the orbit video in Debian's Chromium (it skips, saying so, where none can be installed).
if ! command -v chromium >/dev/null 2>&1 && [[ "$(id -u)" == "0" ]] && command -v apt-get >/dev/null 2>&1; then
  echo "installing Debian's chromium for the browser test"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null 2>&1 \
    || echo "chromium could not be installed: the browser test will skip"
fi
# The GLB tests hand their files to the Khronos glTF validator (npm's gltf-validator; they skip, saying so, without it).
node_dir="${HOME}/.cache/sitcoms3d/node"
if command -v npm >/dev/null 2>&1 && [[ ! -d "$node_dir/node_modules/gltf-validator" ]]; then
  npm install --prefix "$node_dir" --no-audit --no-fund gltf-validator@2.0.0-dev.3.10 >/dev/null 2>&1 \
    || echo "gltf-validator could not be installed: the glTF validation test will skip"
fi
export NODE_PATH="$node_dir/node_modules${NODE_PATH:+:$NODE_PATH}"
venv="${SITCOMS3D_VENV:-.venv}"
# Two pytest-xdist workers (the machine's two cores; NeRF tests train on one thread each), each test file whole on
# one worker so its module fixtures are built once. SITCOMS3D_TEST_WORKERS=0 runs in one process.
exec "$venv/bin/python" -m pytest -n "${SITCOMS3D_TEST_WORKERS:-2}" --dist loadfile "$@"
