"""The report and figures stages' library: the paper's tables and the paired verdict over seeds.

Modules (import them directly; importing this package loads nothing):

``verdict``  paired statistics over fine-tuning seeds (Student-t intervals) and the verdict each supports: pure
``tables``   the tables beside the paper's numbers, the verdict blocks, the inputs read from ``metrics/``
"""
