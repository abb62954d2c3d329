"""``motionhint repro``: the pipeline's runner (several DVC stages at once).

Modules (import them directly; importing this package loads nothing):

``runner``       walks DVC's stage graph and keeps up to N ``dvc repro --single-item`` processes running
``dvc_command``  the DVC command line those processes run (``python -m motionhint.repro.dvc_command``)
"""
