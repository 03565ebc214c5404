"""Differentiable Denavit-Hartenberg kinematics (filled in by the kinematics issue).

This package knows skeletons: DH chains and trees, forward kinematics and fitting joint
angles to markers. It never imports ``capture``.
"""
