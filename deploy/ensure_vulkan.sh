#!/usr/bin/env bash
# Make sure a Vulkan ICD exists so wgpu finds an adapter. On machines without a GPU this
# installs Mesa's lavapipe (CPU Vulkan). Idempotent; does nothing when an ICD is present.
set -euo pipefail
shopt -s nullglob
icds=(/usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json /usr/local/share/vulkan/icd.d/*.json)
if [ ${#icds[@]} -gt 0 ] && ldconfig -p | grep -q libvulkan.so.1; then
    exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
    echo "ensure_vulkan: no Vulkan ICD found; run as root or: apt-get install mesa-vulkan-drivers libvulkan1" >&2
    echo "ensure_vulkan: continuing; GPU paths will fall back to NumPy" >&2
    exit 0
fi
echo "ensure_vulkan: installing mesa-vulkan-drivers (lavapipe)" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
