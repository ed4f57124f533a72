#!/usr/bin/env bash
# mpi_bundle.sh: pack this machine's Open MPI (Debian's 4.1: mpiexec, its plugins, PMIx and the libraries
# they load) so that the MPI programs of a device bundle can run under mpiexec on the GPU machine, which has
# no MPI of its own (issue 29: the CUDA backend under mpirun -np 2, weak scaling on 1-4 ranks).
#
#   bench/mpi_bundle.sh OUT.tar.xz
#
# On the GPU machine:  tar xJf OUT.tar.xz -C /tmp && source /tmp/ompi/env.sh && mpiexec -np 2 ...
# env.sh relocates Open MPI (OPAL_PREFIX) and PMIx (PMIX_PREFIX) into the unpacked tree, puts its libraries
# on LD_LIBRARY_PATH, lets it run as root, and keeps it quiet about the plugins whose libraries the machine
# lacks (InfiniBand verbs, UCX ...: shared memory between local ranks needs none of them).
set -euo pipefail
[ $# -eq 1 ] || { sed -n '2,12p' "$0"; exit 2; }
out=$(realpath -m "$1")
arch=x86_64-linux-gnu
ompi_lib=/usr/lib/$arch/openmpi/lib
pmix=/usr/lib/$arch/pmix2
[ -d "$ompi_lib" ] && [ -d "$pmix" ] || { echo "mpi_bundle.sh: Debian's Open MPI (openmpi-bin, libopenmpi-dev) is not installed" >&2; exit 1; }
stage=$(mktemp -d)
t=$stage/ompi
mkdir -p "$t/bin" "$t/lib/$arch/openmpi" "$t/share" "$t/pmix2" "$t/deps"
for p in orterun orted ompi_info; do cp -L "/usr/bin/$p" "$t/bin/"; done
ln -s orterun "$t/bin/mpiexec"
ln -s orterun "$t/bin/mpirun"
cp -a "$ompi_lib" "$t/lib/$arch/openmpi/"
cp -a /usr/share/openmpi "$t/share/"
cp -a "$pmix/lib" "$t/pmix2/"
[ -d "$pmix/share" ] && cp -a "$pmix/share" "$t/pmix2/"
# The libraries every program and plugin loads, but the C/C++ runtime, which the GPU machine has.
skip='/(libc|libm|libstdc\+\+|libgcc_s|libpthread|libdl|librt|libgomp|ld-linux-x86-64)\.so'
find "$t" -type f \( -name '*.so*' -o -perm -u+x \) -print0 | while IFS= read -r -d '' f; do
  file -b "$f" | grep -q '^ELF' || continue
  ldd "$f" 2>/dev/null | awk '/=> \// {print $3}' | grep -v -E "$skip" | grep -v -E "^(/usr/lib/$arch/openmpi|$pmix)/" || true
done | sort -u | while read -r lib; do
  [ -e "$t/deps/$(basename "$lib")" ] || cp -L "$lib" "$t/deps/"
done
cat > "$t/env.sh" <<'ENV'
# Source me: Open MPI from this folder.
_here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
export OPAL_PREFIX="$_here" PMIX_PREFIX="$_here/pmix2"
export PATH="$_here/bin:$PATH"
export LD_LIBRARY_PATH="$_here/lib/x86_64-linux-gnu/openmpi/lib:$_here/pmix2/lib:$_here/deps${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export OMPI_MCA_mca_base_component_show_load_errors=0 PMIX_MCA_mca_base_component_show_load_errors=0 PMIX_MCA_pcompress_base_silence_warning=1
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_btl_vader_single_copy_mechanism=none
export OMPI_MCA_btl=self,vader OMPI_MCA_pml=ob1
unset _here
ENV
mkdir -p "$(dirname "$out")"
tar -C "$stage" -cJf "$out" ompi
echo "$out: $(du -h "$out" | cut -f1), $(ls "$t/deps" | wc -l) libraries beside Open MPI's own"
rm -rf "$stage"
