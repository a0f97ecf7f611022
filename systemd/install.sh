#!/usr/bin/env bash
# Install (or uninstall) the companion navigator as a systemd service on a Debian/Ubuntu mini-PC.
#
#   sudo systemd/install.sh                 install from this source tree, enable and start
#   sudo systemd/install.sh --no-start      install and enable, do not start
#   sudo systemd/install.sh --uninstall     stop, disable, remove the unit and /opt/companion (keeps config and records)
#   sudo systemd/install.sh --uninstall --purge   also remove /etc/companion, /var/lib/companion and the user
#
# Environment: PREFIX (default /opt/companion), PYTHON (default python3, 3.11 or newer).
set -euo pipefail

PREFIX=${PREFIX:-/opt/companion}
PYTHON=${PYTHON:-python3}
UNIT=/etc/systemd/system/companion.service
CONF_DIR=/etc/companion
STATE_DIR=/var/lib/companion
SRC=$(cd "$(dirname "$0")/.." && pwd)

action=install start=1 purge=0
for arg in "$@"; do
  case "$arg" in
    --uninstall) action=uninstall ;;
    --purge) purge=1 ;;
    --no-start) start=0 ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $arg" >&2; exit 2 ;;
  esac
done

[ "$(id -u)" -eq 0 ] || { echo "install.sh: run as root (sudo)" >&2; exit 1; }
have_systemd() { [ -d /run/systemd/system ]; }

if [ "$action" = uninstall ]; then
  if have_systemd; then
    systemctl disable --now companion.service 2>/dev/null || true
  fi
  rm -f "$UNIT"
  have_systemd && systemctl daemon-reload || true
  rm -rf "$PREFIX"
  if [ "$purge" -eq 1 ]; then
    rm -rf "$CONF_DIR" "$STATE_DIR"
    id companion >/dev/null 2>&1 && userdel companion || true
  fi
  if [ "$purge" -eq 1 ]; then echo "companion uninstalled (config, records and user removed)"
  else echo "companion uninstalled (kept $CONF_DIR and $STATE_DIR)"; fi
  exit 0
fi

"$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
  || { echo "install.sh: $PYTHON is older than 3.11" >&2; exit 1; }

# 1. a dedicated unprivileged user that may open serial ports
if ! id companion >/dev/null 2>&1; then
  useradd --system --home-dir "$STATE_DIR" --no-create-home --shell /usr/sbin/nologin --user-group companion
fi
getent group dialout >/dev/null && usermod -a -G dialout companion

# 2. the software, in its own virtual environment
mkdir -p "$PREFIX"
rm -rf "$PREFIX/src"
cp -a "$SRC" "$PREFIX/src"
rm -rf "$PREFIX/src/.venv" "$PREFIX/src/.git"
"$PYTHON" -m venv "$PREFIX/venv"
"$PREFIX/venv/bin/pip" install --quiet --upgrade pip
"$PREFIX/venv/bin/pip" install --quiet "$PREFIX/src"

# 3. folders and configuration (an existing config is never overwritten)
install -d -m 0755 "$CONF_DIR"
install -d -m 0750 -o companion -g companion "$STATE_DIR"
if [ ! -e "$CONF_DIR/companion.toml" ]; then
  "$PREFIX/venv/bin/companion" config --print-default > "$CONF_DIR/companion.toml"
  sed -i "s|^folder *=.*|folder = \"$STATE_DIR\"|" "$CONF_DIR/companion.toml"  # [recorder] folder
  chmod 0644 "$CONF_DIR/companion.toml"
fi
"$PREFIX/venv/bin/companion" config --check "$CONF_DIR/companion.toml"

# 4. the unit
sed "s|/opt/companion|$PREFIX|g" "$SRC/systemd/companion.service" > "$UNIT"
chmod 0644 "$UNIT"
if have_systemd; then
  systemd-analyze verify "$UNIT"
  systemctl daemon-reload
  systemctl enable companion.service
  [ "$start" -eq 1 ] && systemctl restart companion.service
  systemctl --no-pager status companion.service || true
else
  echo "install.sh: systemd is not running here; unit installed at $UNIT but not enabled"
fi
echo "companion installed: config $CONF_DIR/companion.toml, records $STATE_DIR, logs: journalctl -u companion"
