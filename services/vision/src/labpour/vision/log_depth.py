"""The depth heads regress log(depth + LOG_DEPTH_EPS) (depth in metres; 0 outside a mask). Kept free of torch so
that the metrics, which only read arrays, use the same encoding as the losses."""

LOG_DEPTH_EPS = 1e-4
