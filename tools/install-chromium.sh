#!/bin/sh
# Headless Chromium and its WebDriver for the browser tests (tests/browser.py), from Debian's
# packages `chromium` and `chromium-driver`. Called by the Makefile's install step; never fails it:
# without root or apt-get it says why, and the browser tests skip with the same reason.
set -u
if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" != 0 ]; then
    echo "install-chromium: not root: the browser tests will skip (apt-get install chromium chromium-driver)"
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-chromium: no apt-get: the browser tests will skip (install Chromium and chromedriver)"
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get install -y -q chromium chromium-driver >/dev/null 2>&1 \
    || { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium chromium-driver >/dev/null 2>&1; } \
    || echo "install-chromium: apt-get could not install chromium chromium-driver: the browser tests will skip"
exit 0
