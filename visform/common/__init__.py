"""The bottom layer: errors, angles, validated tables, shape-named array
types and the specs shared by several stages. Imports no stage."""
