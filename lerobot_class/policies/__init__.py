"""CLASS's two LeRobot policy types, laid out as LeRobot's own: `class_knn` (retrieval) and `class_diffusion`
(Diffusion Policy on the CLASS encoder)."""
