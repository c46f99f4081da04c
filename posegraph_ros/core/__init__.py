"""Math on arrays, no policy: SE(2), the graph, factors, solvers, marginals, g2o files."""
