"""bone_eval: bone surface detection and the lambda_c tilt study on recorded sweeps."""

__all__: list[str] = []
