"""The twin behind UR's network interfaces, so the unmodified ur_rtde client drives it.

``reconvla-ur5 twin-server --host 127.0.0.2`` (:mod:`reconvla_ur5.jobs.twin_server`) runs
one MuJoCo twin in wall-clock mode and serves it on that loopback address: RTDE (30004), the
dashboard (29999), the script port (30003), where ur_rtde's control script is accepted and
its register protocol executed, and with ``--gripper`` the gripper's Robotiq URCap socket
(63352).
See docs/twin-server.md. The tests start one in a subprocess with
``tests/support/twin_server.py``, which waits for :data:`READY_LINE`.
"""

READY_LINE = "twin-server ready"
