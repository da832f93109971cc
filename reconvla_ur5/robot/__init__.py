"""The arm: ``Arm``, the backend contract, the ur_rtde backend, gripper, kinematics, safety, UR5 facts."""
