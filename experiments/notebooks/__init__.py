"""Differentiable analysis notebooks (issue 6): what the gradients tell about the paper's theory."""
