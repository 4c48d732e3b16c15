#!/usr/bin/env sh
# Runs its arguments as another host of this machine would see them, for a one-node Slurm test
# (ppo.sbatch's PPO_HOST_WRAPPER): fresh mount and PID namespaces with a private /dev/shm and
# /tmp/iceoryx2, so no iceoryx2 service or process of the learner's side is visible. Needs root.
exec unshare --mount --pid --fork --mount-proc --kill-child=SIGKILL sh -c \
  'mount -t tmpfs tmpfs /dev/shm && mkdir -p /tmp/iceoryx2 && mount -t tmpfs tmpfs /tmp/iceoryx2 && exec "$@"' sh "$@"
