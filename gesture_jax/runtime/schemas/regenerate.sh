#!/usr/bin/env bash
# Regenerates gesture_jax/runtime/messages_generated/ from the .fbs files here.
#
#   gesture_jax/runtime/schemas/regenerate.sh      (from anywhere; needs flatc)
#
# flatc is Debian's flatbuffers-compiler (apt-get install -y
# flatbuffers-compiler; bookworm: flatc 2.0.8). Its Python runs on the
# flatbuffers package pinned in setup.cfg (tests/runtime/test_messages.py
# checks the pair). flatc writes one module per table / enum under the
# schemas' namespace (gesture_jax.runtime.messages_generated) and an empty
# __init__.py in every namespace folder, so it writes into a scratch folder
# and only the modules are copied: the package's own __init__.py files stay.
# The modules are then formatted with the project's yapf settings, which
# .ci/run checks.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../../.." && pwd)"
out="$repo/gesture_jax/runtime/messages_generated"
want="flatc version 2.0.8"
got="$(flatc --version)"
if [ "$got" != "$want" ] && [ -z "${FLATC_ANY_VERSION:-}" ]; then
  echo "regenerate.sh: $got, the checked-in code is from $want (FLATC_ANY_VERSION=1 to go on)" >&2
  exit 1
fi
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
flatc --python -o "$scratch" "$here"/*.fbs
find "$out" -maxdepth 1 -name '*.py' ! -name '__init__.py' -delete
for module in "$scratch"/gesture_jax/runtime/messages_generated/*.py; do
  [ "$(basename "$module")" = __init__.py ] || cp "$module" "$out"/
done
"$repo"/.venv/bin/yapf -i -r "$out"
