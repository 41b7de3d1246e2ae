"""Object extraction, conditional part queries and grasp ranking on trained ``lerftogo`` models."""
