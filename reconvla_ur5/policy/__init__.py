"""Policies behind one protocol: the π0 adapter, the compact sim policy, and the LeRobotDataset episode format they learn from."""
