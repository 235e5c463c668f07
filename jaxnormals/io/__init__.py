"""Reading and writing point clouds.

    from jaxnormals import io
    cloud = io.read_cloud("scan.laz")            # points float64, normals, fields, layout
    io.save_cloud("out.laz", io.with_normals(cloud, normals))   # the input plus normals
    io.read_pcpnet_cloud("pcpnet/", "fandisk100k")              # the benchmark's layout

Modules: `formats` (user clouds by extension), `cloud` (the `Cloud` type and the text
column rule), `ply`, `text`, `npy`, `scans` (LAS/LAZ, E57: optional extra), `paths`
(inputs to outputs), `pcpnet` (the PCPNet text layout, list files, caches), `table`
(numeric text parsing and formatting), `atomic` (atomic writes).
"""

from jaxnormals.io.atomic import atomic_write
from jaxnormals.io.cloud import UNIT_TOLERANCE, Cloud, check_column_names
from jaxnormals.io.formats import (
    CLOUD_EXTENSIONS,
    COLUMN_EXTENSIONS,
    OUTPUT_EXTENSIONS,
    check_extension,
    read_cloud,
    save_cloud,
    with_normals,
    write_cloud,
)
from jaxnormals.io.paths import output_name, plan_outputs
from jaxnormals.io.pcpnet import (
    PointCloud,
    read_pcpnet_cloud,
    read_shape_list,
    write_pcpnet_cloud,
    write_shape_list,
)
from jaxnormals.io.text import TEXT_EXTENSIONS

__all__ = [
    "CLOUD_EXTENSIONS",
    "COLUMN_EXTENSIONS",
    "OUTPUT_EXTENSIONS",
    "TEXT_EXTENSIONS",
    "UNIT_TOLERANCE",
    "Cloud",
    "PointCloud",
    "atomic_write",
    "check_column_names",
    "check_extension",
    "output_name",
    "plan_outputs",
    "read_cloud",
    "read_pcpnet_cloud",
    "read_shape_list",
    "save_cloud",
    "with_normals",
    "write_cloud",
    "write_pcpnet_cloud",
    "write_shape_list",
]
