"""The MuJoCo UR5 twin: the scene, the UR controller emulation and the in-process ur_rtde-shaped
backend; ``server/`` serves it over UR's network ports."""
