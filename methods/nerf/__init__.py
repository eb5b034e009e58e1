"""NeRF with joint camera-pose refinement: BARF (coarse-to-fine), NeRF-- (learned focal), NeRF (poses frozen).

Pure torch building blocks (rays, encoding, field, render, poses) plus a trainer and the harness methods.
"""
