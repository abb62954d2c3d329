"""MLflow tracking of the pipeline's runs (never a stage output: no number depends on it).

Modules (import them directly; importing this package loads nothing):

``runs``     the store, the experiment, the parent run of a pipeline run and a run per stage (``stage_run``)
``clients``  the two ways a stage talks to a store: MLflow's REST API over urllib, or MLflow's own client
``server``   the private MLflow server ``motionhint repro`` starts for the stages of one run
"""
