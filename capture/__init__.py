"""Synchronized multi-camera ingest (filled in by the capture issue).

This package knows cameras, videos, the sync hardware and images. It never imports
``kinematics`` or ``torch_gpdm``.
"""
