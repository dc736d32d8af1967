#!/bin/sh
# Run a command in its own network and mount namespaces (needs root, or a user namespace):
# its own loopback, /dev/shm and /run/netns, so that several checkouts can run their DDS tests
# at once without seeing each other's participants, shared-memory segments or test hosts.
#   test/isolated.sh .venv/bin/python -m pytest -q test
exec unshare --net --mount --fork sh -c 'ip link set lo up && mount -t tmpfs -o size=4g tmpfs /dev/shm && mkdir -p /run/netns && mount -t tmpfs tmpfs /run/netns && exec "$@"' isolated "$@"
