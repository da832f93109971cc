"""Demonstrations on the arm: an operator drives the TCP (keyboard, SpaceMouse) or moves it by
hand (freedrive), and each episode is recorded as a LeRobotDataset v3 with the features of the
twin's demonstrations (``reconvla-ur5 record-demos --robot ur5``; docs/demos-on-the-arm.md)."""
