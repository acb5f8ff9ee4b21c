#!/usr/bin/env bash
# Make sure Debian's Chromium is installed for the console's browser test (tests/web/test_web_browser.py
# drives /usr/bin/chromium with Playwright; Playwright's own browser download is never used).
# Idempotent; does nothing when /usr/bin/chromium runs.
set -euo pipefail
if [ -x /usr/bin/chromium ] && /usr/bin/chromium --version >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
    echo "ensure_chromium: /usr/bin/chromium not found; run as root or: apt-get install chromium" >&2
    exit 0
fi
echo "ensure_chromium: installing chromium (Debian)" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq chromium >/dev/null
