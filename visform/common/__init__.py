"""The bottom layer: errors, angles, validated tables, shape-named array
types (``types``, their one home), neighbour pairs and the specs shared by
several stages. Imports no stage."""
