"""Episodes, observations, point clouds and keyframes."""
