"""Pictures of labelled meshes: label colours, scenes and renderers, the interactive viewer."""
