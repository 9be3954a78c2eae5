#!/usr/bin/env bash
# Builds the bearloc image (make image / make image-offline; docs/docker.md).
#
#   docker/build-image.sh            install the dependencies from PyPI during the build
#   docker/build-image.sh --offline  install them from a wheelhouse built here on the host with `pip wheel`
#                                    (cached under $BEARLOC_DOCKER_CACHE, keyed by a hash of pyproject.toml);
#                                    the build itself then needs no network at all
#   docker/build-image.sh --wheels   only make sure that wheelhouse exists (the test builds it while
#                                    debootstrap runs)
#
# Environment: IMAGE (tag, bearloc:latest), BASE_IMAGE (python:3.11-slim; any base with Python 3.11,
# `python3 -m venv` and useradd), PYTHON (the host interpreter that runs `pip wheel`; it must be the
# base's Python minor version, 3.11, since the wheels carry its ABI tag), BEARLOC_DOCKER_CACHE
# (${XDG_CACHE_HOME:-~/.cache}/bearloc-docker).
#
# The build context is a tar stream of exactly what the image needs (plus the wheelhouse as wheelhouse/),
# so it does not depend on which builder (classic or BuildKit) reads which .dockerignore.
set -euo pipefail
cd "$(dirname "$0")/.."
IMAGE=${IMAGE:-bearloc:latest}
BASE_IMAGE=${BASE_IMAGE:-python:3.11-slim}
PYTHON=${PYTHON:-python3}
CACHE=${BEARLOC_DOCKER_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/bearloc-docker}
offline=0
wheels_only=0
case "${1:-}" in
  --offline) offline=1 ;;
  --wheels) offline=1; wheels_only=1 ;;
  "") ;;
  *) echo "usage: $0 [--offline | --wheels]" >&2; exit 2 ;;
esac

# The classic builder when this docker CLI has no buildx (Debian's docker.io; CLI 23+ without the plugin
# refuses BuildKit builds), BuildKit otherwise, unless DOCKER_BUILDKIT says.
if [ -z "${DOCKER_BUILDKIT:-}" ]; then
  if docker buildx version >/dev/null 2>&1; then export DOCKER_BUILDKIT=1; else export DOCKER_BUILDKIT=0; fi
fi

sources=(pyproject.toml README.md service client sim_robot docker/Dockerfile)
args=(--build-arg "BASE_IMAGE=$BASE_IMAGE" -t "$IMAGE" -f docker/Dockerfile)

if [ "$offline" -eq 0 ]; then
  tar -c --exclude=__pycache__ --exclude='*.pyc' "${sources[@]}" | docker build "${args[@]}" -
  exit 0
fi

pyver=$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$pyver" != "3.11" ]; then
  echo "error: $PYTHON is Python $pyver; the wheelhouse must be built by Python 3.11, the image's" >&2
  exit 2
fi
key=$(sha256sum pyproject.toml | cut -c1-16)
name="wheels-cp311-$(uname -m)-$key"
wheels="$CACHE/$name"
if [ ! -f "$wheels/.complete" ]; then
  echo "building the wheelhouse $wheels"
  mkdir -p "$CACHE"
  tmp=$(mktemp -d "$CACHE/$name.tmp-XXXXXX")  # a run beside this one builds its own
  # the project's runtime dependencies and its build backend (pip builds bearloc itself inside the image,
  # in an isolated environment that needs setuptools from the wheelhouse too)
  "$PYTHON" - > "$tmp.requirements" <<'PY'
import tomllib
p = tomllib.load(open("pyproject.toml", "rb"))
print("\n".join(p["build-system"]["requires"] + p["project"]["dependencies"]))
PY
  "$PYTHON" -m pip wheel -q --disable-pip-version-check -w "$tmp" -r "$tmp.requirements"
  touch "$tmp/.complete"
  rm -f "$tmp.requirements"
  if [ -e "$wheels/.complete" ]; then rm -rf "$tmp"; else rm -rf "$wheels" && mv "$tmp" "$wheels"; fi
fi
[ "$wheels_only" -eq 1 ] && exit 0
tar -c --exclude=__pycache__ --exclude='*.pyc' "${sources[@]}" \
  -C "$CACHE" --exclude=.complete --transform "s,^$name,wheelhouse," "$name" \
  | docker build "${args[@]}" --build-arg WHEELHOUSE=wheelhouse -
