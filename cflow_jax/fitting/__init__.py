"""What runs EM for the user (layer 4): ``cj.fit`` (``training``), the capacity search
(``capacity``), hidden-state sweeps (``sweep``, its compiled program ``sweep_program``, its
result: ``results.sweep_result``) and a C-FlowHMM started where a Gaussian HMM ends (``flow_start``).
"""
