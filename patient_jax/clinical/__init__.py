"""Clinical use: CT isocentering from the mesh (`clinical.isocentering`) and the Table-5
study on synthetic patients (`clinical.study`)."""
