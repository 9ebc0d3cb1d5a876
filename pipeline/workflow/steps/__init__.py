"""One module per DAG rule: ``run(ctx, inputs, outputs, wildcards)`` of each step.

``ctx`` is the run context (:mod:`pipeline.workflow.context`, read from ``work/run.json``);
``inputs``, ``outputs``, ``wildcards`` are the rule's (Snakemake's named lists, or any object
with the same attributes). The rule's script (``workflow/scripts/<rule>.py``) calls its step
through :func:`pipeline.workflow.runner.main` (logging, exit status 2 on bad input).

=================  ======================================================================
step               what it does
=================  ======================================================================
check_inputs       read the SBET and the pulses completely, check the time base
unpack_bag         hash a compressed ROS 1 part, decompress it once for every reader
decode_ranges      one side's laser readings in GPS time, outliers marked (in the
                   estimate_nominal job, first)
estimate_nominal   one side's rough mounting pose from frames across the flight
measure_frames     one side's frames of one time chunk: LED centres, resection
chain_frames       one side's chunks gathered, checked, chained to the body frame; its motion
                   smoothed over the flight (processing.estimator: smoother)
hash_inputs        SHA-256 of the small input files
hash_bag_file      SHA-256 (and MCAP chunk CRCs) of one data file of the recording
write_products     baseline.h5 and trajectories.h5 into work/publish/
publish_products   both complete products put in place (hard links)
write_report       the QC report
=================  ======================================================================

Each step imports only what it uses: the code hash in its rule's params covers exactly those
modules (:func:`pipeline.workflow.context.code_hash`).
"""
