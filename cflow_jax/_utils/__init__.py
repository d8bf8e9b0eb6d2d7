"""Private utilities under every layer; they know nothing of HMMs.

``compile_cache`` jax's persistent compilation cache (turned on when cflow_jax is imported),
``fit_compile`` the XLA options of a fit's programs, ``memory_maps`` clears jax's caches near
the kernel's memory-map limit, ``progress`` progress bars from jitted loops, ``side_by_side``
calls of one compiled program on the CPU's cores, ``atomic_dir`` atomic directory replacement,
``lazy`` the names of a package that was one module, ``process_state`` the lock held while
process-wide state (stdout, warning filters) is swapped.
"""
