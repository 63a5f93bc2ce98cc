"""The 3D viewer: ``vihe view`` (scene content, drawing, the live server and the HTML file)."""
