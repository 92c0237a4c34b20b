"""Study orchestration: command line, search-space loading, Ray Tune and MLflow wiring, analysis."""
