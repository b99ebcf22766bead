# Headless Chromium for the HMI browser tests (bash snippet for .ci/run; exports
# CELLCTL_CHROMIUM). Debian's own package: Playwright drives it through executable_path, so no
# browser download is needed (the CI machine reaches only the package registries). Installed in
# a subshell with `set -euo pipefail`; any failure aborts the snippet.
(
    set -euo pipefail
    if ! [ -x /usr/lib/chromium/chromium ] && ! command -v chromium >/dev/null 2>&1; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
    fi
) || { echo "chromium-ci: could not install Debian's chromium" >&2; exit 1; }
# /usr/bin/chromium is Debian's wrapper script; the binary itself takes Playwright's flags as-is.
if [ -x /usr/lib/chromium/chromium ]; then
    export CELLCTL_CHROMIUM=/usr/lib/chromium/chromium
else
    CELLCTL_CHROMIUM="$(command -v chromium)"
    export CELLCTL_CHROMIUM
fi
