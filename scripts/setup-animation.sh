#!/usr/bin/env bash
# What the glTF / BVH / HTML-preview tests need beyond the project's venv (called by scripts/setup.sh):
# - .venv-blender: Blender as a Python module (bpy 5.0.1, Python 3.11), in a venv of its own because bpy pins
#   numpy < 2; the Blender import test runs it as a subprocess;
# - chromium-headless-shell from Debian's apt (needs root; skipped with a message when apt-get is not usable);
# - three.js from the npm registry into .vendor/node_modules, vendored into every `preview --html` page, and the
#   Khronos glTF validator.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv-blender/bin/python ]; then
  "${PYTHON:-python3}" -m venv .venv-blender
fi
.venv-blender/bin/python -m pip install -q "bpy==5.0.1"
if ! command -v chromium-headless-shell >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium-headless-shell >/dev/null
  else
    echo "setup-animation: install chromium-headless-shell (apt) for the browser preview test" >&2
  fi
fi
command -v npm >/dev/null || { echo "setup-animation: npm (Node.js) is needed to vendor three.js for preview --html: apt-get install npm" >&2; exit 1; }
# gltf-validator: the Khronos glTF validator, run on the exported .glb by tests/workflow/test_animation_export.py
npm install --silent --no-audit --no-fund --prefix .vendor "three@0.187.0" "gltf-validator@2.0.0-dev.3.10"
