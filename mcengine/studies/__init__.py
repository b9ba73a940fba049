"""The front-ends: each turns a validated config into results on disk (sweep, run,
boundary, gradient, reproduce), sharing one preflight and one output policy."""
