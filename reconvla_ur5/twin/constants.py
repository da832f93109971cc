"""The twin's cell in one place: table, robot placement, home pose, cameras, safety limits.

Frames. The world frame of the MuJoCo scene **is** the robot's base frame as the UR
controller reports it (URDF link ``base``, "ROS base_link to UR 'Base'"; ``base_link``
is that frame turned by π about z). So ``getActualTCPPose()``, object poses and table
coordinates are all in one frame: x forward over the table, z up, origin at the centre
of the robot's mounting flange on the table top. The table top is the plane z = 0; the
floor is at z = -TABLE_HEIGHT_M.

Robot side physics: timestep 2 ms (implicitfast), arm joints driven by stiff position
servos with velocity feed-forward and gravity compensation (the controller in
``controller.py`` generates the joint references).
"""

from __future__ import annotations

import numpy as np

# --- physics -------------------------------------------------------------------------
PHYSICS_DT_S = 0.002  # one physics step; the controller runs every step (500 Hz)

# Teach mode (freedrive): viscous damping of each arm joint while the arm yields to a push
# (N·m·s/rad); gravity is compensated. A 20 N push at the TCP near home moves it at 0.15–0.3
# m/s; let go, it coasts under 2 cm and is at rest (< 3 mm/s) within 0.3 s.
TEACH_DAMPING_NMS_PER_RAD = (100.0, 100.0, 50.0, 8.0, 8.0, 8.0)

# --- table (a box whose top face is z = 0) --------------------------------------------
TABLE_HEIGHT_M = 0.75                      # table top above the floor
TABLE_CENTER_XY_M = (0.40, 0.0)            # centre of the top face in the base frame
TABLE_HALF_EXTENTS_XY_M = (0.55, 0.60)     # the top spans x in [-0.15, 0.95], y in [-0.6, 0.6]
TABLE_THICKNESS_M = 0.04
TABLE_RGBA = (0.62, 0.52, 0.42, 1.0)
FLOOR_RGBA = (0.35, 0.35, 0.38, 1.0)

# The reachable tabletop region where tasks place objects (base frame, metres): in front
# of the robot, inside the UR5's 0.85 m reach with the gripper pointing down.
WORKSPACE_X_M = (0.30, 0.70)
WORKSPACE_Y_M = (-0.30, 0.30)

# --- robot placement -------------------------------------------------------------------
# URDF ``base_link`` sits on the table top at the origin, yawed by π so that the URDF
# ``base`` frame (UR's Base) coincides with the world frame.
BASE_LINK_POS_M = (0.0, 0.0, 0.0)
BASE_LINK_YAW_RAD = np.pi

# Home: gripper pointing straight down, TCP (fingertips' centre) at about
# (0.45, 0.0, 0.30) m in the base frame, elbow up. Found once by IK and rounded.
HOME_Q_RAD = (2.8966, -1.6887, 1.6477, -1.5298, -1.5708, -0.2450)

# --- gripper (Robotiq 2F-85-like, sim/gripper_2f85.xml) -------------------------------
GRIPPER_STROKE_M = 0.085                 # full opening between the finger pads
GRIPPER_SPEED_MPS = (0.020, 0.150)       # Robotiq speed 0..255 maps onto this range
GRIPPER_FORCE_N = (20.0, 235.0)          # Robotiq force 0..255 maps onto this range

# --- cameras ---------------------------------------------------------------------------
IMAGE_SIZE = (128, 128)                  # (height, width) the sim cell records and runs at
# Fixed third-person camera: position and the point it looks at (base frame, metres).
SCENE_CAMERA_POS_M = (1.45, -0.65, 0.95)
SCENE_CAMERA_TARGET_M = (0.35, 0.0, 0.18)
SCENE_CAMERA_FOVY_DEG = 48.0
# Wrist camera on the gripper body (gripper frame: z = approach direction, fingers close
# along x): beside the fingers, looking down the approach axis.
WRIST_CAMERA_POS_M = (0.0, 0.07, 0.06)
WRIST_CAMERA_TARGET_M = (0.0, 0.0, 0.26)
WRIST_CAMERA_FOVY_DEG = 75.0

# --- lighting / rendering --------------------------------------------------------------
LIGHT_DIR = (0.3, 0.25, -1.0)            # directional key light, base frame
LIGHT_DIFFUSE = (0.7, 0.7, 0.7)
SHADOW_SIZE = 1024                       # the default 4096 dominates render time (docs/bench-twin.md)
# The policy's frames have no shadows: the arm's shadow covered the objects in the wrist view
# (docs/sim-policy.md, "Frames"), and the shadow map cost 80 % of the render time.
CAST_SHADOWS = False

# --- safety (protective stops) ---------------------------------------------------------
# TCP safety box (base frame, metres): a protective stop when the TCP leaves it. z_min lies
# below the table top so that touching the table is caught by the force limit first.
SAFETY_BOX_MIN_M = (-0.20, -0.65, -0.02)
SAFETY_BOX_MAX_M = (0.95, 0.65, 0.90)
# Net contact force that the environment applies to one robot part (a link, or the
# gripper as a whole), low-pass filtered over CONTACT_FORCE_FILTER_S.
CONTACT_FORCE_LIMIT_N = 120.0
CONTACT_FORCE_FILTER_S = 0.01
# Joint position limits as in the URDF (±2π, elbow ±π); ProtectiveStopLimits may narrow them.
URDF_JOINT_LIMIT_RAD = (2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi)
# Joint speed above which a Cartesian command counts as a singularity (rad/s): the joints' own
# maximum (≈180°/s), below a factory-default safety configuration's joint speed limit (191°/s).
JOINT_SPEED_LIMIT_RADPS = (3.15, 3.15, 3.15, 3.2, 3.2, 3.2)
# A factory-default UR5's safety configuration (what ``twin-server`` enforces unless asked for a
# cell's): PolyScope's default force limit, no TCP box or planes, the joint limits above.
FACTORY_FORCE_LIMIT_N = 150.0
# What the emulated controller answers to "PolyscopeVersion", per series (the in-process
# backend and the dashboard server alike), and the version in it as RTDE reports it
# (ur_rtde picks its stream rate from the major: 3 CB, 5 e-series).
POLYSCOPE_VERSION_TEXT = {"cb": "URSoftware 3.15.7.106331 (Dec 13 2021)",
                          "e": "URSoftware 5.11.1.108318 (Mar 23 2021)"}
CONTROLLER_VERSION = {series: tuple(int(n) for n in text.split()[1].split("."))
                      for series, text in POLYSCOPE_VERSION_TEXT.items()}
