"""The console's viser front end: the 3D scene and one module per GUI panel."""
