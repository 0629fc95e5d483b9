# Source me: installs Intel MKL's static libraries from PyPI into target/mkl-env (once,
# about 1 GB) and exports MKLROOT for `cargo build --features mkl` (see build.rs).
#   source bench/mkl-env.sh && cargo build --release --features mkl
_msg_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_msg_env="$_msg_root/target/mkl-env"
if [ ! -f "$_msg_env/lib/libmkl_core.a" ] || [ ! -f "$_msg_env/lib/libmkl_sequential.a" ]; then
  mkdir -p "$_msg_root/target"
  if python3 -c "import ensurepip, venv" 2>/dev/null; then
    python3 -m venv "$_msg_env" && "$_msg_env/bin/pip" install --quiet --no-cache-dir --retries 5 mkl-static mkl-include
  else
    python3 -m pip install --quiet --no-cache-dir --retries 5 --prefix "$_msg_env" mkl-static mkl-include
  fi || { echo "bench/mkl-env.sh: could not install mkl-static from PyPI" >&2; return 1; }
fi
export MKLROOT="$_msg_env"
unset _msg_root _msg_env
