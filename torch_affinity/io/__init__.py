"""Reading and writing user files: EXR images, PNG previews, meshes, point sets, with atomic writes."""
