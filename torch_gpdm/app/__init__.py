"""What ties the packages together: the command line (and, later, the pipeline and tracking).

Unlike the rest of ``torch_gpdm``, modules here may import ``kinematics`` and ``capture``.
"""
