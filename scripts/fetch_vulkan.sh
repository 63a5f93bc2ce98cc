#!/usr/bin/env bash
# Fetch a software Vulkan driver (Mesa 25 lavapipe from Debian bookworm-backports) and the Vulkan
# loader into .venv/vulkan/, for machines with no Vulkan device (SAPIEN/ManiSkill need one).
# Does nothing when a Vulkan driver is installed (a GPU user's driver must win). Needs apt-get
# and dpkg-deb; reuses the mirror URIs of this machine's own Debian sources.
set -euo pipefail
cd "$(dirname "$0")/.."
dest=${VIHE_VULKAN_DIR:-.venv/vulkan}
for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d; do
  if ls "$d"/*.json >/dev/null 2>&1; then echo "[vulkan] a Vulkan driver is installed ($d); nothing to fetch"; exit 0; fi
done
if [ -f "$dest/lvp_icd.json" ]; then echo "[vulkan] software Vulkan already in $dest"; exit 0; fi
command -v apt-get >/dev/null && command -v dpkg-deb >/dev/null || { echo "[vulkan] needs apt-get and dpkg-deb (Debian/Ubuntu)" >&2; exit 1; }
uri=$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
[ -n "$uri" ] || uri=$(awk '$1=="deb" && $0 ~ /debian/ {for(i=2;i<=NF;i++) if ($i ~ /^(http|https|file):/) {print $i; exit}}' /etc/apt/sources.list 2>/dev/null || true)
[ -n "$uri" ] || { echo "[vulkan] no Debian mirror found in this machine's apt sources" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/lists/partial" "$work/cache/archives/partial" "$work/debs"
key="[signed-by=/usr/share/keyrings/debian-archive-keyring.gpg]"
printf 'deb %s %s bookworm-backports main\ndeb %s %s bookworm main\n' "$key" "$uri" "$key" "$uri" > "$work/sources.list"
apt=(-o Dir::Etc::sourcelist="$work/sources.list" -o Dir::Etc::sourceparts=- -o Dir::State::Lists="$work/lists"
     -o Dir::Cache="$work/cache" -o Debug::NoLocking=1 -o APT::Sandbox::User=root)
echo "[vulkan] fetching Mesa lavapipe from bookworm-backports"
apt-get "${apt[@]}" -qq update
(cd "$work/debs" && apt-get "${apt[@]}" -qq download mesa-vulkan-drivers/bookworm-backports \
    libdrm2/bookworm-backports libdrm-amdgpu1/bookworm-backports libvulkan1)
tmp="$dest.partial"
rm -rf "$tmp" && mkdir -p "$tmp"
for f in "$work"/debs/*.deb; do dpkg-deb -x "$f" "$tmp"; done
lib="$(cd "$tmp" && pwd)/usr/lib/x86_64-linux-gnu"
missing=$(LD_LIBRARY_PATH="$lib" ldd "$lib/libvulkan_lvp.so" | awk '/not found/{print $1}')
[ -z "$missing" ] || { echo "[vulkan] lavapipe needs libraries this machine lacks: $missing" >&2; exit 1; }
final="$(cd "$(dirname "$dest")" && pwd)/$(basename "$dest")"
printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "%s/usr/lib/x86_64-linux-gnu/libvulkan_lvp.so", "api_version": "1.4.305"}}\n' "$final" > "$tmp/lvp_icd.json"
rm -rf "$dest" && mv "$tmp" "$dest"
echo "[vulkan] software Vulkan in $dest"
