"""Perception: the pilot's eyes.

Pre-operative mapping (CTA volume -> 3D centerline tree), and per frame: 2D vessel segmentation
(Otsu) -> 2D centerline, guidewire segmentation (SA-UNet) -> skeleton -> tracked tip endpoint.
Everything here works on images and volumes only; it never sees the simulator's ground truth.
"""
