"""The learned half of TriFlow (torch): sparse voxel tensors and, later, the networks."""
