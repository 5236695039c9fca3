"""The 2D3D-MATR reference numbers several layers share, each defined once (read from its code:
shared/docs/2d3dmatr-reference.md). Configs take their defaults from here; so do the functions that have one."""

MATCH_RADIUS_3D = 0.0375  # m: a pixel's point and a cloud point match (GT correspondences, coarse GT, fine positives,
#                           image / fragment overlap)
MATCH_RADIUS_2D = 8.0  # px at REFERENCE_WIDTH: the same in the image; also PnP-RANSAC's reprojection threshold
REFERENCE_WIDTH = 640  # px: the image width every pixel radius is given at (scaled to the image's own width)
DEPTH_LIMIT = 6.0  # m: depth beyond this is not used
PNP_ITERATIONS = 50000  # PnP-RANSAC iterations of the evaluation protocol
PNP_CONFIDENCE = 0.99
