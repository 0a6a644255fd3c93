"""Cubic stylization: deformed-field types, the guided (Liu & Jacobson) and learned deformations, the original PicaNeRF loss, and the mesh stylizer."""
