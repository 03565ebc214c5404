"""VGPDS, the variational GP dynamical system: a Bayesian GP-LVM whose latents carry a temporal
GP prior, trained by its collapsed variational bound (``model``), with the ARD RBF psi statistics
(``psi``), the latents' temporal posterior (``temporal``) and missing-data reconstruction of a new
sequence (``missing``)."""

from .missing import VGPDSPredictor, VGPDSReconstruction, reconstruct_missing
from .model import VGPDS, VGPDSHistory

__all__ = ["VGPDS", "VGPDSHistory", "VGPDSPredictor", "VGPDSReconstruction", "reconstruct_missing"]
