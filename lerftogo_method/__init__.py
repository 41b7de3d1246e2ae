"""The ``lerftogo`` nerfstudio method: Nerfacto-derived geometry plus a LERF language field."""
