"""Policies behind one protocol: the π0 adapter, the compact sim policy, a policy served over
websockets (``remote/``), and the LeRobotDataset format they learn from."""
