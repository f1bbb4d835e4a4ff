#!/usr/bin/env bash
# Screenshots of the recordings in the native Rerun viewer, rendered headless (Xvfb + Mesa's
# software Vulkan), as small PNGs under docs/images/ for the README.
#
#   docs/screenshots.sh [RECORDINGS_DIR] [OUT_DIR]
#
# RECORDINGS_DIR (default recordings/) holds what these write:
#   tisim experiment seed --recordings recordings            # seed-open.rrd, seed-fd.rrd, seed-neural.rrd
#   tisim experiment sweep --model runs/seed/models/light --plants 20 --t-end 0.1 --out recordings
#                                                            # sweep-chebyshev-worst.rrd, sweep-random_smooth-worst.rrd
#   tisim simulate transport --out runs/transport --record recordings/transport-fd.rrd      # transport-fd.rrd
# Each file is shown with its default blueprint at the last time of the run, at 1600x1000.
# Installs xvfb, Mesa's Vulkan driver and ImageMagick with apt-get when they are missing (Debian).
set -euo pipefail

cd "$(dirname "$0")/.."
recordings=${1:-recordings}
out=${2:-docs/images}
rerun=${RERUN:-.venv/bin/rerun}
python=${PYTHON:-.venv/bin/python}
size=1600x1000

[ -x "$rerun" ] || { echo "Error: $rerun not found (run make test first, or set RERUN=)" >&2; exit 1; }
[ -d "$recordings" ] || { echo "Error: $recordings: no such folder (see the usage at the top of $0)" >&2; exit 1; }

need=()
command -v xvfb-run > /dev/null || need+=(xvfb xauth)
[ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ] || ls /usr/share/vulkan/icd.d/lvp_icd.*.json > /dev/null 2>&1 \
    || need+=(mesa-vulkan-drivers libvulkan1)
command -v convert > /dev/null || need+=(imagemagick)
if [ ${#need[@]} -gt 0 ]; then
    echo "installing ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" > /dev/null
fi

mkdir -p "$out"
shots=$(mktemp -d)
trap 'rm -rf "$shots"' EXIT
found=0
for file in "$recordings"/seed-open.rrd "$recordings"/seed-fd.rrd "$recordings"/seed-neural.rrd \
            "$recordings"/sweep-*-worst.rrd "$recordings"/transport-*.rrd; do
    [ -f "$file" ] || continue
    found=$((found + 1))
    name=$(basename "$file" .rrd)
    start=$(date +%s)
    WGPU_BACKEND=vulkan timeout 180 xvfb-run -a -s "-screen 0 ${size}x24" \
        "$rerun" "$file" --window-size "$size" --screenshot-to "$shots/$name.png" > "$shots/$name.log" 2>&1 \
        || { echo "Error: the viewer failed on $file (log below)" >&2; tail -5 "$shots/$name.log" >&2; exit 1; }
    # the viewer renders at twice the window size; back to 1600 px wide, 256 colours (well under 300 KB)
    convert "$shots/$name.png" -resize "${size%x*}x" -colors 256 "PNG8:$out/$name.png"
    echo "$out/$name.png ($(($(stat -c %s "$out/$name.png") / 1024)) KB, $(($(date +%s) - start)) s)"
done
[ "$found" -gt 0 ] || { echo "Error: no seed-*.rrd, sweep-*-worst.rrd or transport-*.rrd in $recordings" >&2; exit 1; }
