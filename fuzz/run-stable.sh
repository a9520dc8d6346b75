#!/bin/sh
# Builds a libFuzzer target with stable rustc and runs it: the coverage
# instrumentation cargo-fuzz asks of nightly is stable `-C` options, and
# without a sanitizer (the code is safe Rust) nothing else needs nightly.
#
#   fuzz/run-stable.sh fuzz rdt_datagrams 600
#   fuzz/run-stable.sh firmware-proto/fuzz serial_stream 600
#
# The corpus grows in DIR/corpus/TARGET; a crash is saved in
# DIR/artifacts/ and the exit status is libFuzzer's (0: none found).
set -eu
dir=$1 target=$2 seconds=${3:-60}
triple=$(rustc -vV | sed -n 's/^host: //p')
cd "$dir"
RUSTFLAGS="--cfg fuzzing -Cpasses=sancov-module \
-Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters \
-Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares \
-Cdebug-assertions -Coverflow-checks" \
    cargo build --release --target "$triple" --bin "$target"
mkdir -p "corpus/$target" artifacts
exec "target/$triple/release/$target" "corpus/$target" \
    -artifact_prefix=artifacts/ -max_total_time="$seconds" -print_final_stats=1
