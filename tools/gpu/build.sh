#!/usr/bin/env bash
# Builds, on a machine with a Rust toolchain (the package registries are all it needs:
# docs/gpu.md), the stripped and gzipped `--features cuda` binaries that tools/gpu/check.sh runs
# on a GPU machine without a toolchain: target/gpu/memseg.gz and target/gpu/cuda_parity.gz
# (about 35 MB together, under the device tool's 64 MiB carry limit). Then carry target/gpu and
# run check.sh there.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p target/gpu
cargo build --release --locked -p memseg-cli --features cuda
cp target/release/memseg target/gpu/memseg
test_bin=$(cargo test --release --locked -p memseg-train --features cuda --test cuda_parity --no-run \
  --message-format=json | python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "cuda_parity" and m.get("executable"):
        print(m["executable"])')
cp "$test_bin" target/gpu/cuda_parity
strip target/gpu/memseg target/gpu/cuda_parity
gzip -f -9 target/gpu/memseg target/gpu/cuda_parity
du -ch target/gpu/* | tail -1
