"""Triangle meshes and ray queries (Embree), shared by lumitexel assembly and the renderer."""
