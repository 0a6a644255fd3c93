#!/usr/bin/env bash
# Liu & Jacobson's own cubic stylization (HTDerekLiu/CubicStylization_Cpp) on its eleven meshes.
#
#   benchmarks/lj_reference.sh [CUBIC_REPO [LIBIGL_REPO]]
#
# CUBIC_REPO, LIBIGL_REPO: clone URLs or local git repositories (a checkout or a bare/mirror
# git directory) of HTDerekLiu/CubicStylization_Cpp and libigl/libigl; defaults the GitHub URLs.
# Environment (all optional):
#   LJ_CPP, LIBIGL   the same two (the arguments win)
#   WORK             build and output folder (default build/lj_reference)
#   LAMBDAS          default "0.2 1.0"
#   MESHES           mesh names of the authors' meshes/ folder (default: all of its .obj files)
#   JOBS             parallel compiler jobs (default 2)
#
# What it does: clones the authors' repository, checks out libigl at the commit of its `libigl`
# submodule, installs Eigen 3 (apt-get install -y libeigen3-dev) where it is missing, builds the
# authors' utils/*.cpp header-only with g++ -O3 -DNDEBUG (as their CMake's release build) and
# a driver written here: their cubicStylization_cmd/main.cpp with the input mesh, lambda and
# output path on the command line (they are a mesh name under a compiled-in folder, and a fixed
# output name) and timers. Their source is used as it is. Each mesh is stylized at each lambda
# on one core (taskset -c 0), writing
#   WORK/out/NAME_lambda_L.obj    their result (their unit-box, mean-centred coordinates)
#   WORK/out/NAME_lambda_L.json   iterations, last relative displacement, seconds (wall and CPU)
# benchmarks/lj_compare.py then stylizes the same meshes with picawarp and compares.
set -euo pipefail

CUBIC=${1:-${LJ_CPP:-https://github.com/HTDerekLiu/CubicStylization_Cpp.git}}
IGL=${2:-${LIBIGL:-https://github.com/libigl/libigl.git}}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
WORK=${WORK:-$ROOT/build/lj_reference}
LAMBDAS=${LAMBDAS:-"0.2 1.0"}
JOBS=${JOBS:-2}
mkdir -p "$WORK/out" "$WORK/obj"
WORK=$(cd "$WORK" && pwd)

# ---- sources --------------------------------------------------------------------------------
if [ ! -d "$WORK/CubicStylization_Cpp" ]; then
    git clone --quiet "$CUBIC" "$WORK/CubicStylization_Cpp"
fi
SRC=$WORK/CubicStylization_Cpp
IGL_COMMIT=$(git -C "$SRC" ls-tree HEAD libigl | awk '{print $3}')
echo "CubicStylization_Cpp $(git -C "$SRC" rev-parse --short HEAD); libigl submodule at $IGL_COMMIT"
if [ ! -f "$WORK/libigl/include/igl/cotmatrix.h" ]; then
    rm -rf "$WORK/libigl"
    if [ -d "$IGL" ]; then
        git clone --quiet --no-checkout --shared "$IGL" "$WORK/libigl"
    else
        git init --quiet "$WORK/libigl"
        git -C "$WORK/libigl" fetch --quiet --depth 1 "$IGL" "$IGL_COMMIT"
    fi
    git -C "$WORK/libigl" -c advice.detachedHead=false checkout --quiet "$IGL_COMMIT"
fi

# ---- Eigen ----------------------------------------------------------------------------------
EIGEN=${EIGEN_DIR:-/usr/include/eigen3}
if [ ! -f "$EIGEN/Eigen/Core" ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
    $SUDO apt-get install -y libeigen3-dev
fi

# ---- the driver -----------------------------------------------------------------------------
cat > "$WORK/driver.cpp.new" <<'EOF'
// cubicStylization_cmd/main.cpp of HTDerekLiu/CubicStylization_Cpp, with
//   cubic_stylization INPUT.obj LAMBDA OUTPUT.obj
// in place of its compiled-in mesh folder and output name, timers, and a JSON line on stdout.
#include <igl/readOBJ.h>
#include <igl/writeOBJ.h>

#include <cube_style_data.h>
#include <cube_style_precomputation.h>
#include <cube_style_single_iteration.h>
#include <normalize_unitbox.h>

#include <chrono>
#include <cstdio>
#include <ctime>
#include <iostream>
#include <string>

int main(int argc, char *argv[])
{
    using namespace Eigen;
    using namespace std;
    if (argc != 4)
    {
        cerr << "usage: " << argv[0] << " INPUT.obj LAMBDA OUTPUT.obj" << endl;
        return 2;
    }
    MatrixXd V, U;
    MatrixXi F;
    cube_style_data data;
    data.lambda = stod(argv[2]);
    if (!igl::readOBJ(argv[1], V, F)) return 1;
    auto t0 = chrono::steady_clock::now();
    clock_t c0 = clock();
    normalize_unitbox(V);
    RowVector3d meanV = V.colwise().mean();
    V = V.rowwise() - meanV;
    U = V;

    // set a constrained point F(0,0)
    data.bc.resize(1,3);
    data.bc << V.row(F(0,0));
    data.b.resize(1);
    data.b << F(0,0);

    cube_style_precomputation(V,F,data);
    auto t1 = chrono::steady_clock::now();

    int maxIter = 1000;
    double stopReldV = 1e-3;
    int iterations = 0;
    for (int iter=0; iter<maxIter; iter++)
    {
        cube_style_single_iteration(V,U,data);
        iterations = iter + 1;
        if (data.reldV < stopReldV) break;
    }
    auto t2 = chrono::steady_clock::now();
    double cpu = double(clock() - c0) / CLOCKS_PER_SEC;
    igl::writeOBJ(argv[3],U,F);

    double pre = chrono::duration<double>(t1 - t0).count();
    double its = chrono::duration<double>(t2 - t1).count();
    printf("{\"input\": \"%s\", \"lambda\": %g, \"vertices\": %ld, \"faces\": %ld, \"pinned_vertex\": %d, "
           "\"iterations\": %d, \"converged\": %s, \"final_displacement\": %.6g, "
           "\"seconds_precomputation\": %.4f, \"seconds_iterations\": %.4f, \"seconds\": %.4f, "
           "\"cpu_seconds\": %.4f}\n",
           argv[1], data.lambda, (long)V.rows(), (long)F.rows(), (int)F(0,0), iterations,
           data.reldV < stopReldV ? "true" : "false", data.reldV, pre, its, pre + its, cpu);
    return 0;
}
EOF
if cmp -s "$WORK/driver.cpp.new" "$WORK/driver.cpp"; then
    rm "$WORK/driver.cpp.new"  # unchanged: no rebuild
else
    mv "$WORK/driver.cpp.new" "$WORK/driver.cpp"
fi

# ---- build (header-only libigl) -------------------------------------------------------------
BIN=$WORK/cubic_stylization
CXXFLAGS="-O3 -DNDEBUG -std=c++14 -w -I$WORK/libigl/include -I$EIGEN -I$SRC/utils"
STALE=""
for cpp in "$SRC"/utils/*.cpp "$WORK/driver.cpp"; do
    obj=$WORK/obj/$(basename "$cpp" .cpp).o
    if [ ! -f "$obj" ] || [ "$cpp" -nt "$obj" ]; then STALE="$STALE $cpp"; fi
done
if [ -n "$STALE" ]; then
    echo "compiling$STALE (g++ $CXXFLAGS)"
    printf '%s\n' $STALE |
        xargs -P "$JOBS" -I{} sh -c 'g++ '"$CXXFLAGS"' -c "$1" -o "'"$WORK"'/obj/$(basename "$1" .cpp).o"' _ {}
fi
if [ ! -x "$BIN" ] || [ -n "$STALE" ]; then
    g++ -O3 "$WORK"/obj/*.o -o "$BIN" -pthread
fi

# ---- runs -----------------------------------------------------------------------------------
ONE_CORE=""; command -v taskset >/dev/null && ONE_CORE="taskset -c 0"
if [ -n "${MESHES:-}" ]; then
    NAMES=$MESHES
else
    NAMES=$(cd "$SRC/meshes" && ls *.obj | sed 's/\.obj$//')
fi
for name in $NAMES; do
    for lam in $LAMBDAS; do
        out=$WORK/out/${name}_lambda_${lam}
        $ONE_CORE "$BIN" "$SRC/meshes/$name.obj" "$lam" "$out.obj" > "$out.json"
        echo "$name lambda $lam: $(cat "$out.json")"
    done
done
echo "results in $WORK/out"
