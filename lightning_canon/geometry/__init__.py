"""Pure, batched tensor geometry: rotations, cameras, canonical mesh, rasterizer, solvers.

Conventions (docs/design.md section 3): column vectors; OpenCV cameras (+x right, +y down, +z
forward); extrinsics map world to camera, ``x_cam = R_cam_world @ x_world + t_cam_world``;
intrinsics in pixels of the image the tensor holds, pixel centres at integer + 0.5. An alignment
rotation maps the sequence frame to the cube frame, ``x_cube = R_cube_seq @ x_seq``, so the aligned
camera is ``R_cam_cube = R_cam_seq @ R_cube_seq.T``.
"""

from lightning_canon.geometry.cameras import (
    CameraUpdate,
    IntrinsicsUpdate,
    crop_camera,
    crop_resize_camera,
    pad_camera,
    project,
    resize_camera,
    rotate_camera_inplane,
)
from lightning_canon.geometry.mesh import (
    Mesh,
    build_canonical_mesh,
    cube_mesh,
    load_mesh,
    nearest_vertex,
    save_mesh,
    sphere_mesh,
)
from lightning_canon.geometry.pca import PCAFrame, apply_similarity, normalize_camera, pca_frame
from lightning_canon.geometry.pnp import (
    PnPBatchResult,
    PnPResult,
    feature_grid_intrinsics,
    grid_pixel_centers,
    solve_pnp,
    solve_pnp_batch,
)
from lightning_canon.geometry.rasterize import BoxRender, Raster, rasterize, render_box
from lightning_canon.geometry.rotations import (
    geodesic_deg,
    matrix_to_rotation_6d,
    project_to_so3,
    random_rotation,
    rotation_6d_to_matrix,
    rotation_x,
    rotation_y,
    rotation_z,
)
from lightning_canon.geometry.wahba import (
    RansacWahbaResult,
    WahbaResult,
    ransac_wahba,
    weighted_wahba,
)

__all__ = [
    "CameraUpdate",
    "IntrinsicsUpdate",
    "Mesh",
    "PCAFrame",
    "PnPBatchResult",
    "PnPResult",
    "BoxRender",
    "RansacWahbaResult",
    "Raster",
    "WahbaResult",
    "apply_similarity",
    "build_canonical_mesh",
    "crop_camera",
    "crop_resize_camera",
    "cube_mesh",
    "feature_grid_intrinsics",
    "geodesic_deg",
    "grid_pixel_centers",
    "load_mesh",
    "matrix_to_rotation_6d",
    "nearest_vertex",
    "normalize_camera",
    "pad_camera",
    "pca_frame",
    "project",
    "project_to_so3",
    "random_rotation",
    "ransac_wahba",
    "rasterize",
    "render_box",
    "resize_camera",
    "rotate_camera_inplane",
    "rotation_6d_to_matrix",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "save_mesh",
    "solve_pnp",
    "solve_pnp_batch",
    "sphere_mesh",
    "weighted_wahba",
]
