#!/usr/bin/env bash
# An OCI image of the release, built from scratch with buildah (no base image is pulled, so it
# builds where only the package registries are reachable):
#   /opt/ppo-iox/        the release tarball's tree (bin/, lib/, share/ppo-iox/)
#   /lib, /lib64         the C library the binaries were built against (glibc: libc, libm, libdl,
#                        librt, libpthread and the loader), copied from this host
#   /work                the working directory: runs go to /work/runs (mount a volume there)
# Entrypoint orchestrator, so `podman run IMAGE up --task Hopper` trains. /dev/shm is the
# runtime's: give it room (`--shm-size=1g`; a Kubernetes emptyDir with medium Memory).
#
#   scripts/image.sh [--tarball FILE] [--tag NAME] [--archive FILE.tar]
# --archive also writes the image as an OCI archive (`podman load -i`, `docker load -i`).
# Prints the image's name and id on its last line.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
die() { echo "image: $*" >&2; exit 2; }

version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$root/Cargo.toml" | head -1)
tarball="$root/dist/ppo-iox-$version-x86_64-linux.tar.gz" tag="localhost/ppo-iox:$version" archive=""
while [ $# -gt 0 ]; do
  case "$1" in
    --tarball) tarball=${2:?--tarball takes a file}; shift 2 ;;
    --tag) tag=${2:?--tag takes a name}; shift 2 ;;
    --archive) archive=${2:?--archive takes a file}; shift 2 ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
[ -f "$tarball" ] || die "no release at $tarball: make dist first"
command -v buildah >/dev/null || die "buildah not found: apt-get install buildah"

work=$(mktemp -d)
ctr=""
cleanup() {
  [ -n "$ctr" ] && buildah rm "$ctr" >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT

# The root filesystem, laid out here, then copied into an empty container in one layer.
fs="$work/rootfs"
mkdir -p "$fs/opt" "$fs/work/runs" "$fs/tmp" "$fs/dev/shm" "$fs/proc" "$fs/etc"
chmod 1777 "$fs/tmp"
tar xzf "$tarball" -C "$work"
mv "$work"/ppo-iox-*-x86_64-linux "$fs/opt/ppo-iox"
# The C library: every glibc object the binaries and bundled libraries load, at the paths the
# loader looks in.
for f in "$fs"/opt/ppo-iox/bin/* "$fs"/opt/ppo-iox/lib/*; do
  ldd "$f" | awk '/=>/ && $3 ~ /^\// {print $3} /^\t\/lib/ {print $1}'
done | sort -u | while read -r lib; do
  case "$lib" in "$fs"/*) continue ;; esac
  mkdir -p "$fs$(dirname "$lib")"
  cp -L "$lib" "$fs$lib"
done
printf 'root:x:0:0:root:/work:/sbin/nologin\n' >"$fs/etc/passwd"
printf 'root:x:0:\n' >"$fs/etc/group"
printf 'hosts: files dns\n' >"$fs/etc/nsswitch.conf"

ctr=$(buildah from scratch)
buildah copy --quiet "$ctr" "$fs" / >/dev/null
commit=$("$fs/opt/ppo-iox/bin/orchestrator" --version | sed -n 's/.*commit \([^,]*\),.*/\1/p')
buildah config \
  --entrypoint '["/opt/ppo-iox/bin/orchestrator"]' --cmd '["--help"]' \
  --workingdir /work --env PATH=/opt/ppo-iox/bin --volume /work/runs \
  --label org.opencontainers.image.title=ppo-iox \
  --label org.opencontainers.image.version="$version" \
  --label org.opencontainers.image.revision="$commit" \
  --label org.opencontainers.image.licenses="MIT OR Apache-2.0" \
  --os linux --arch amd64 "$ctr"
id=$(buildah commit --quiet --rm "$ctr" "$tag")
ctr=""
if [ -n "$archive" ]; then
  rm -f "$archive"
  buildah push --quiet "$tag" "oci-archive:$archive:$tag"
  echo "image: wrote $archive"
fi
echo "image: $tag $id"
