"""`patient_jax.isocenter`, the name the README documents: CT isocentering
(`patient_jax.clinical.isocentering`) and the table's calibration (`patient_jax.geometry.table`),
re-exported. An alias for users; nothing inside the package imports it."""

from patient_jax.clinical.isocentering import (DEFAULT_ISOCENTER_HEIGHT, PARTS, IsocenterResult, isocenter, measure,
                                               part_vertices, run_isocenter, side_view)
from patient_jax.geometry.table import (TablePlane, load_calibration, save_calibration, table_from_extrinsics,
                                        table_plane)

__all__ = ["PARTS", "TablePlane", "IsocenterResult", "table_plane", "part_vertices", "isocenter",
           "save_calibration", "load_calibration", "table_from_extrinsics", "DEFAULT_ISOCENTER_HEIGHT", "measure",
           "side_view", "run_isocenter"]
