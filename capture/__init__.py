"""Synchronized multi-camera capture: from a recording session to 2-D marker detections (and, with
the calibration and triangulation modules, to 3-D marker trajectories).

* ``capture.sync``: ``GenlockDongle``, the driver of the Orangkucing Labs Genlock Dongle
  (57600 8N1 serial, write-mostly, every command logged with a host timestamp).
* ``capture.simulated``: the dongle simulated behind a pseudo-terminal (``PtyGenlock``) or the
  ``genlock://`` pyserial URL, for tests and dry runs.
* ``capture.video``: video files, GoPro chapter joining, frame timing checks, lossless writing.
* ``capture.session``: a recording session (manifest, cameras, offsets) and its synchronized
  frame sets; ``capture.offsets``: offsets from a flash or from audio.
* ``capture.detect``: white-marker detection by threshold + LoG (Lin et al., WACV 2017).

This package knows cameras, videos, the sync hardware and images. It imports neither
``kinematics`` nor ``torch_gpdm`` (nor torch). Submodules are
imported on demand (``from capture.session import Session``), so ``import capture`` stays light.
"""
