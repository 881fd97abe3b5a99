# Sourced by ./demo, ./test and tests/bench/run.py: a virtual environment in .venv with the project
# installed (re-installed only when pyproject.toml or constraints.txt changed since the last install; every package pinned by constraints.txt), and debian_tools.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv="$here/.venv"
stamp="$venv/.installed-$(cat "$here/pyproject.toml" "$here/constraints.txt" | sha256sum | cut -c1-16)"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
if [ ! -e "$stamp" ]; then
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -c "$here/constraints.txt" pip
  # the build backend too: PIP_CONSTRAINT reaches the isolated build environment
  PIP_CONSTRAINT="$here/constraints.txt" "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -c "$here/constraints.txt" -e "$here[test]"
  rm -f "$venv"/.installed-*
  touch "$stamp"
fi
export PATH="$venv/bin:$PATH"

# The Debian tools the vcan harness (the user-mode Linux route, can-utils) and the systemd unit checks use;
# installed when missing and this is root on Debian, else the tests that need them say so.
debian_tools() {
  local need=() pair
  for pair in patchelf:patchelf insmod:kmod candump:can-utils ip:iproute2 systemd-analyze:systemd; do
    command -v "${pair%%:*}" >/dev/null 2>&1 || need+=("${pair##*:}")
  done
  [ "${#need[@]}" -eq 0 ] && return 0
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing ${need[*]}" >&2
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
  else
    echo "missing ${need[*]} (Debian packages); what needs them will say so" >&2
  fi
}
