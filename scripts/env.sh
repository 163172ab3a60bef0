# Source this file (bash): `source scripts/env.sh`. It makes a shell ready to run the mof stack:
# the project venv, the colcon install/ (mof_msgs and the mof_ros package), the library path the
# ROS 2 wheels need, and the loopback-only DDS settings this project always uses.
_mof_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ ! -x "$_mof_root/.venv/bin/python" ]; then
  echo "mof: $_mof_root/.venv is missing; run scripts/setup first" >&2
  return 1 2>/dev/null || exit 1
fi
# shellcheck disable=SC1091
source "$_mof_root/.venv/bin/activate"
if [ -f "$_mof_root/install/setup.bash" ]; then
  # colcon's setup scripts read unset variables; relax nounset while sourcing.
  _mof_had_u=0; case $- in *u*) _mof_had_u=1; set +u;; esac
  # shellcheck disable=SC1091
  source "$_mof_root/install/setup.bash"
  [ "$_mof_had_u" = 1 ] && set -u
fi
# setup.bash leaves the venv out of the ament index; the wheels' packages live there.
case ":${AMENT_PREFIX_PATH:-}:" in *":$VIRTUAL_ENV:"*) ;; *) export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$VIRTUAL_ENV";; esac
# rclpy needs the generated message libraries on the loader path before Python starts.
for _mof_lib in "$_mof_root/install/mof_msgs/lib" "$VIRTUAL_ENV/lib"; do
  case ":${LD_LIBRARY_PATH:-}:" in *":$_mof_lib:"*) ;; *) export LD_LIBRARY_PATH="$_mof_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}";; esac
done
# DDS discovery must never leave loopback on these machines.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# Fast DDS profile that binds every listening socket to 127.0.0.1 and uses no multicast
# (config/fastdds_localhost.xml; docs/loop.md, "Network and security"); a profile set already wins.
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$_mof_root/config/fastdds_localhost.xml}"
export FASTDDS_DEFAULT_PROFILES_FILE="${FASTDDS_DEFAULT_PROFILES_FILE:-$FASTRTPS_DEFAULT_PROFILES_FILE}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
# torch's OpenMP threads: GOMP's default spins ~300000 times before a waiting thread sleeps, which
# on a loaded 2-core machine made a 2-thread training step 2x slower (5-28x in an earlier
# measurement); sleeping at once (OMP_WAIT_POLICY=PASSIVE, this file's setting until stop 18) makes
# every parallel region wake a sleeping thread instead, 30 % of a 2-thread bf16 policy chunk. A
# short spin (3000, microseconds) catches a chunk's back-to-back regions and wastes next to
# nothing: training under load as fast as PASSIVE, the chunk within 10-25 % of the default's
# (docs/policy.md). An OMP_WAIT_POLICY or GOMP_SPINCOUNT set already wins.
if [ -z "${OMP_WAIT_POLICY+x}" ]; then export GOMP_SPINCOUNT="${GOMP_SPINCOUNT:-3000}"; fi
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-$MUJOCO_GL}"
export MOF_ROOT="$_mof_root"
unset _mof_root _mof_lib _mof_had_u
