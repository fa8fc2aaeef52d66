# shellcheck shell=bash
# Sourced by scripts/test and scripts/demo: makes a fresh Debian-like machine ready.
# - as root, installs the Debian packages the suite needs (mosquitto, libsystemd-dev, pkg-config,
#   chromium, ...);
#   otherwise says which are missing;
# - creates .venv with Python >= 3.11 and installs this package with its test extras
#   (and the systemd extra when libsystemd can be found by pkg-config).
# Re-running is cheap: pip is skipped while pyproject.toml is unchanged.

# mosquitto: the tests' MQTT broker; libsystemd-dev + pkg-config + gcc: building systemd-python;
# openssl: test certificates (MQTT and KONSENS TLS); systemd: systemd-analyze for the unit checks;
# chromium: the headless browser that tests the view's page (tests/test_view_browser.py).
RFKON_DEB_PACKAGES=(mosquitto libsystemd-dev pkg-config gcc openssl systemd chromium)

rfkon_log() { printf '[rfkon] %s\n' "$*" >&2; }

rfkon_system_packages() {
    local missing=() p
    for p in "${RFKON_DEB_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        rfkon_log "installing Debian packages: ${missing[*]}"
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq >/dev/null || rfkon_log "apt-get update failed; trying the install anyway"
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
        # The Debian package starts a system broker; the tests start their own on free ports.
        if command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
            systemctl disable --now mosquitto >/dev/null 2>&1 || true
        fi
    else
        rfkon_log "missing Debian packages: ${missing[*]} (run as root, or: sudo apt-get install ${missing[*]});"
        rfkon_log "tests that need them will be skipped with that reason"
    fi
}

rfkon_python() {
    local c
    for c in python3.13 python3.12 python3.11 python3; do
        if command -v "$c" >/dev/null &&
            "$c" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
            command -v "$c"
            return 0
        fi
    done
    rfkon_log "Python >= 3.11 is required"
    return 1
}

rfkon_venv() {
    local root py stamp want extras
    root=$(pwd)
    if [ ! -x .venv/bin/python ]; then
        py=$(rfkon_python)
        rfkon_log "creating .venv with $py"
        if ! "$py" -m venv .venv; then
            rm -rf .venv
            if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
                rfkon_log "python venv failed; installing python3-venv"
                DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
                    python3-venv python3-dev >/dev/null
                "$py" -m venv .venv || return 1
            else
                rfkon_log "python venv failed; as root: apt-get install python3-venv"
                return 1
            fi
        fi
    fi
    extras="test"
    if pkg-config --exists libsystemd 2>/dev/null; then extras="test,systemd"; fi
    want="$(sha256sum pyproject.toml | cut -c1-16)-$extras"
    stamp=.venv/.rfkon-installed
    if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
        rfkon_log "installing rfkon[$extras] into .venv"
        .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
        if ! .venv/bin/python -m pip install -q --disable-pip-version-check -e "$root[$extras]"; then
            [ "$extras" = test ] && return 1
            # systemd-python builds from source; without a compiler or Python headers it fails.
            # The daemons then run without sd_notify/journald (said once at start-up).
            rfkon_log "installing with the systemd extra failed; installing rfkon[test] without it"
            extras="test"
            want="$(sha256sum pyproject.toml | cut -c1-16)-$extras"
            .venv/bin/python -m pip install -q --disable-pip-version-check -e "$root[$extras]"
        fi
        echo "$want" >"$stamp"
    fi
    export PATH="$root/.venv/bin:$PATH"
}
