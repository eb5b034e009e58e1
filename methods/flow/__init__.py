"""The flow family: dense optical flow, two-view fits on it, chains and pose graphs of relative poses (flow-essential, and the base of transnet)."""
