#!/usr/bin/env bash
# Install or upgrade pfleet into a virtual environment under a fixed prefix.
#
#   deploy/install.sh [--prefix DIR] [--source DIR] [--python PYTHON]
#   deploy/install.sh --keys DIR --id ID [--etc DIR] [--group G]   (fleet identity only)
#
# * PREFIX (default /opt/pfleet) gets venv/ and bin/pfleet (a symlink for the units).
# * Idempotent: the source tree's fingerprint is stored in PREFIX/installed.sha256;
#   when it matches, the script changes nothing and says so.
# * Upgrades in place: a changed source tree is reinstalled into the same venv.
# * Needs nothing beyond Python >= 3.11 with venv and the Python package index. For the
#   systemd units, a system Python (not one under /home or /root: ProtectHome hides it;
#   the script warns).
# * --keys: copy identity ID from a `pfleet keys` directory to ETC/keys (default
#   /etc/pfleet/keys; owned by root, readable by group G only: directory 0750, keys
#   0640): ca.pem, roster.json, ID.pem, ID.key, ID.mavlink.key; never ca.key. G
#   (default pfleet) is the group the services run as; as root, the system user and
#   group pfleet are created if missing (no login, home /var/lib/pfleet). Installs
#   nothing else.
set -euo pipefail

prefix=/opt/pfleet
source_dir=$(cd "$(dirname "$0")/.." && pwd)
python=python3
keys_dir=""
key_id=""
etc=/etc/pfleet
group=pfleet

die() { echo "install.sh: $*" >&2; exit 1; }
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=${2:?--prefix needs a directory}; shift 2 ;;
    --source) source_dir=${2:?--source needs a directory}; shift 2 ;;
    --python) python=${2:?--python needs an interpreter}; shift 2 ;;
    --keys) keys_dir=${2:?--keys needs a directory}; shift 2 ;;
    --id) key_id=${2:?--id needs an identity}; shift 2 ;;
    --etc) etc=${2:?--etc needs a directory}; shift 2 ;;
    --group) group=${2:?--group needs a group name}; shift 2 ;;
    -h|--help) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) die "unknown option '$1' (see --help)" ;;
  esac
done

if [ -n "$keys_dir" ]; then
  [ -n "$key_id" ] || die "--keys needs --id ID (the identity of this host)"
  for f in ca.pem roster.json "$key_id.pem" "$key_id.key"; do
    [ -f "$keys_dir/$f" ] || die "no $f in '$keys_dir' (pfleet keys --dir $keys_dir issue $key_id ...)"
  done
  if [ "$(id -u)" = 0 ] && [ "$group" = pfleet ] && ! getent passwd pfleet >/dev/null; then
    # the services' own user (systemd units: User=pfleet), never a login
    nologin=$(command -v nologin || echo /usr/sbin/nologin)
    useradd --system --user-group --home-dir /var/lib/pfleet --no-create-home \
      --shell "$nologin" --comment "pfleet services" pfleet \
      || die "cannot create the system user pfleet (useradd)"
    echo "created system user and group pfleet (no login)"
  fi
  if [ "$(id -u)" = 0 ]; then
    getent group "$group" >/dev/null || die "no group '$group' (--group names the services' group)"
  fi
  umask 077
  install -d -m 750 "$etc/keys"
  install -m 644 "$keys_dir/ca.pem" "$keys_dir/roster.json" "$keys_dir/$key_id.pem" "$etc/keys/"
  install -m 640 "$keys_dir/$key_id.key" "$etc/keys/"
  if [ -f "$keys_dir/$key_id.mavlink.key" ]; then
    install -m 640 "$keys_dir/$key_id.mavlink.key" "$etc/keys/"
  fi
  if [ "$(id -u)" = 0 ]; then chown -R "root:$group" "$etc/keys"; fi
  echo "fleet identity $key_id installed in $etc/keys (root, readable by group $group)"
  exit 0
fi

[ -f "$source_dir/pyproject.toml" ] || die "no pyproject.toml in source '$source_dir'"
command -v "$python" >/dev/null || die "python interpreter '$python' not found"
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || die "pfleet needs Python >= 3.11; '$python' is $("$python" -V 2>&1)"
# The units' ProtectHome=yes hides /home, /root and /run/user from the services: a venv
# on an interpreter installed there (pyenv, conda, a user's build) cannot start under
# systemd (status 203/EXEC, restarted every 2 s; tests/test_deploy_systemd.py).
base_prefix=$("$python" -c 'import os, sys; print(os.path.realpath(sys.base_prefix))')
case "$base_prefix/" in
  /home/*|/root/*|/run/user/*)
    echo "install.sh: WARNING: $python lives in $base_prefix, which the systemd units" \
         "hide (ProtectHome=yes): the services will not start (status 203/EXEC)." \
         "For the units install with a system Python: --python /usr/bin/python3" >&2 ;;
esac

# Fingerprint of everything that ends up installed: the package sources and metadata.
fingerprint=$(cd "$source_dir" && find pyproject.toml pfleet_cli.py agent basestation protocol sim \
    -type f \( -name '*.py' -o -name '*.toml' -o -name '*.json' -o -name '*.json5' -o -name '*.md' \) \
    -not -path '*/__pycache__/*' | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -d' ' -f1)
stamp="$prefix/installed.sha256"

if [ -x "$prefix/venv/bin/pfleet" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$fingerprint" ]; then
  echo "pfleet is up to date in $prefix (source $fingerprint); nothing changed"
  exit 0
fi

mkdir -p "$prefix/bin"
if [ ! -x "$prefix/venv/bin/python" ]; then
  echo "creating virtual environment $prefix/venv"
  "$python" -m venv "$prefix/venv"
  "$prefix/venv/bin/python" -m pip install --quiet --upgrade pip
fi
echo "installing pfleet from $source_dir into $prefix/venv"
# --force-reinstall --no-deps for pfleet itself (its version may not change between
# builds), then a normal install that only fetches dependencies that are missing.
"$prefix/venv/bin/python" -m pip install --quiet "$source_dir"
"$prefix/venv/bin/python" -m pip install --quiet --no-deps --force-reinstall "$source_dir"
ln -sfn "$prefix/venv/bin/pfleet" "$prefix/bin/pfleet"
echo "$fingerprint" > "$stamp.tmp" && mv "$stamp.tmp" "$stamp"
"$prefix/bin/pfleet" --help >/dev/null || die "installed pfleet does not run"
echo "pfleet installed in $prefix (source $fingerprint); command: $prefix/bin/pfleet"
