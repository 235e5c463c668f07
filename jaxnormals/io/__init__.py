"""Reading and writing point clouds.

    from jaxnormals import io
    cloud = io.read_cloud("scan.laz")            # points float64, normals, fields, layout
    io.save_cloud("out.laz", io.with_normals(cloud, normals))   # the input plus normals
    io.read_cloud("scan.pcd", normals="replace")  # its normals are about to be replaced
    cloud.sensors, cloud.sensor_index            # E57 stations, a PCD VIEWPOINT, or None
    io.read_pcpnet_cloud("pcpnet/", "fandisk100k")              # the benchmark's layout

Modules: `formats` (user clouds by extension), `cloud` (the `Cloud` type and the text
column rule), `ply`, `text`, `npy`, `pcd` (PCL, through pypcd4), `scans` (LAS/LAZ, E57:
optional extra), `paths` (inputs to outputs), `pcpnet` (the PCPNet text layout, list
files, caches), `table` (numeric text parsing and formatting), `atomic` (atomic writes).
"""

from jaxnormals.io.atomic import atomic_write
from jaxnormals.io.cloud import NORMALS_MODES, UNIT_TOLERANCE, Cloud, check_column_names
from jaxnormals.io.formats import (
    CLOUD_EXTENSIONS,
    COLUMN_EXTENSIONS,
    OUTPUT_EXTENSIONS,
    check_extension,
    holes,
    not_a_cloud,
    read_cloud,
    save_cloud,
    with_normals,
    write_cloud,
)
from jaxnormals.io.paths import output_name, plan_outputs
from jaxnormals.io.pcd import PCD_EXTENSIONS
from jaxnormals.io.pcpnet import (
    PCPNetShape,
    read_pcpnet_cloud,
    read_shape_list,
    write_pcpnet_cloud,
    write_shape_list,
)
from jaxnormals.io.text import TEXT_EXTENSIONS

__all__ = [
    "CLOUD_EXTENSIONS",
    "COLUMN_EXTENSIONS",
    "NORMALS_MODES",
    "OUTPUT_EXTENSIONS",
    "PCD_EXTENSIONS",
    "TEXT_EXTENSIONS",
    "UNIT_TOLERANCE",
    "Cloud",
    "PCPNetShape",
    "atomic_write",
    "check_column_names",
    "check_extension",
    "holes",
    "not_a_cloud",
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
