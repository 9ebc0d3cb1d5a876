# Combine both sides with the POS: trajectories at the POS epochs, baseline at the pulse times.
# One job writes both products, so a failure of either (disk full, bad input) leaves neither;
# they are written into work/publish/ and put in place by publish_products only when both are
# complete, so an interrupted or failed rerun keeps the last good products (docs/faults.md).


rule hash_inputs:
    # SHA-256 of every input file for the provenance (ICD section 5): reads every byte of the
    # recording once, so it runs as its own job alongside the measurement
    input:
        files=[INPUTS["config"], *INPUTS["bags"], INPUTS["sbet"], INPUTS["pulses"], INPUTS["calibration"]],
        inputs=WORK / "inputs.h5",
    output:
        WORK / "input_hashes.json",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "hash_inputs.log",
    benchmark:
        OUT / "benchmarks" / "hash_inputs.tsv"
    script:
        "../scripts/hash_inputs.py"


rule write_products:
    input:
        hashes=WORK / "input_hashes.json",
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
        sbet=INPUTS["sbet"],
        pulses=INPUTS["pulses"],
        inputs=WORK / "inputs.h5",
    output:
        # not the products themselves: Snakemake deletes a job's outputs before it starts, and
        # the last good products must stay until both new ones are complete (publish_products)
        baseline=WORK / "publish" / "baseline.h5",
        trajectories=WORK / "publish" / "trajectories.h5",
        done=WORK / "publish" / "products.json",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "write_products.log",
    benchmark:
        OUT / "benchmarks" / "write_products.tsv"
    script:
        "../scripts/write_products.py"


localrules:
    publish_products,


rule publish_products:
    # both complete products into output_dir: hard links renamed into place (milliseconds), in
    # the main Snakemake process (also with the SLURM executor). The input is the list that
    # write_products writes last, not the products: a hard link shares its source's time, and
    # Snakemake touches the outputs when the job ends (pipeline.workflow.stages.publish_products)
    input:
        WORK / "publish" / "products.json",
    output:
        baseline=OUT / "baseline.h5",
        trajectories=OUT / "trajectories.h5",
    run:
        from pipeline.workflow.stages import publish_products

        publish_products(input[0], [output.baseline, output.trajectories])
