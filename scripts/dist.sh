#!/usr/bin/env bash
# Lays out a release of the built binaries (protocol/src/install.rs names the tree):
#   bin/             orchestrator, actor, learner, RUNPATH $ORIGIN/../lib
#   lib/             libmujoco and every other library they load that is not the system's own
#   share/ppo-iox/   Gymnasium's and dm_control's model files, examples, configs, docs, licenses
#
#   scripts/dist.sh [--profile release|debug] [--out DIR]   dist/ppo-iox-<version>-x86_64-linux.tar.gz
#   scripts/dist.sh [--profile …] --prefix DIR              the same tree into DIR (make install)
#
# The system's own libraries are the C library's (glibc: libc, libm, libdl, librt, libpthread, the
# loader); everything else ldd resolves (libmujoco, libgcc_s) is copied into lib/. EGL, which
# rendering opens at run time, is the host's (Mesa). The binaries must be built first (make dist).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
die() { echo "dist: $*" >&2; exit 2; }

profile=release out="$root/dist" prefix=""
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) profile=${2:?--profile takes release or debug}; shift 2 ;;
    --out) out=${2:?--out takes a directory}; shift 2 ;;
    --prefix) prefix=${2:?--prefix takes a directory}; shift 2 ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done
case "$profile" in release|debug) ;; *) die "--profile $profile: use release or debug" ;; esac
[ "$(uname -m)" = x86_64 ] || die "releases are built on x86-64 Linux only (MuJoCo's library is the x86-64 wheel's)"

name=ppo-iox
version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$root/Cargo.toml" | head -1)
[ -n "$version" ] || die "no version in Cargo.toml's [workspace.package]"
bins=(orchestrator actor learner)
target="$root/target/$profile"
for b in "${bins[@]}"; do
  [ -x "$target/$b" ] || die "$target/$b is missing: build first (make dist does: cargo build --release --workspace --bins)"
done
[ -d "$root/third_party/assets" ] || die "third_party/ is missing: run scripts/setup.sh"
command -v patchelf >/dev/null || die "patchelf not found: apt-get install patchelf (scripts/setup.sh installs it as root)"

system_library() {
  case "$1" in
    linux-vdso.so.*|ld-linux-x86-64.so.*|libc.so.*|libm.so.*|libdl.so.*|librt.so.*|libpthread.so.*) return 0 ;;
    libutil.so.*|libresolv.so.*|libnsl.so.*) return 0 ;;
  esac
  return 1
}

if [ -n "$prefix" ]; then
  stage=$prefix
  mkdir -p "$stage"
else
  base="$name-$version-x86_64-linux"
  mkdir -p "$out"
  out=$(cd "$out" && pwd)
  stage="$out/$base"
  rm -rf "$stage"
fi
share="$stage/share/$name"
mkdir -p "$stage/bin" "$stage/lib" "$share/third_party" "$share/licenses"

for b in "${bins[@]}"; do
  install -m 0755 "$target/$b" "$stage/bin/$b"
  # Each library ldd resolves (through the build tree's RUNPATH) that the system does not give.
  while read -r lib _ path _; do
    system_library "$lib" && continue
    [ "$path" = "not" ] && die "$b needs $lib, which ldd cannot find"
    [ -f "$stage/lib/$lib" ] || install -m 0644 "$(readlink -f "$path")" "$stage/lib/$lib"
  done < <(ldd "$target/$b" | awk '/=>/ {print $1, $2, $3, $4}')
  patchelf --set-rpath '$ORIGIN/../lib' "$stage/bin/$b"
done

cp -r "$root/third_party/assets" "$root/third_party/dm_control" "$share/third_party/"
cp -r "$root/examples" "$root/configs" "$root/docs" "$share/"
cp "$root/README.md" "$root/LICENSE-MIT" "$root/LICENSE-APACHE" "$share/"
python3 - "$root/third_party/wheels" "$share/licenses" <<'PY'
import pathlib, sys, zipfile
wheels, dest = map(pathlib.Path, sys.argv[1:])
for project in ("mujoco", "gymnasium", "dm_control"):
    [wheel] = sorted(wheels.glob(f"{project}-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        for n in z.namelist():
            if ".dist-info/licenses/" in n and not n.endswith("/"):
                out = dest / project / n.split(".dist-info/licenses/", 1)[1]
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(z.read(n))
PY

# The release must stand alone: every library resolves from lib/ or the system.
for b in "${bins[@]}"; do
  if env -u LD_LIBRARY_PATH ldd "$stage/bin/$b" | grep -q 'not found'; then
    die "$stage/bin/$b: $(ldd "$stage/bin/$b" | grep 'not found' | tr -s ' \t' ' ')"
  fi
done

# The newest glibc symbol version any binary or library asks for: the oldest glibc it runs on.
glibc=$(for f in "$stage"/bin/* "$stage"/lib/*; do objdump -T "$f"; done | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1)
echo "dist: needs ${glibc/_/ } or newer on the host"

if [ -n "$prefix" ]; then
  echo "dist: installed $name $version into $prefix (bin/, lib/, share/$name/)"
  exit 0
fi
tarball="$out/$base.tar.gz"
# Reproducible: sorted names, no owners, the commit's time as every file's.
mtime=$(git -C "$root" log -1 --format=%ct 2>/dev/null || echo 0)
tar --sort=name --owner=0 --group=0 --numeric-owner --mtime="@$mtime" \
  -C "$out" -czf "$tarball.tmp" "$base"
mv "$tarball.tmp" "$tarball"
rm -rf "$stage"
echo "dist: $tarball ($(du -h "$tarball" | cut -f1))"
