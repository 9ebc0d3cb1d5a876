# Check the SBET and pulses first. Per side: decode ranges, measure the frames of each time chunk (LED centres, correspondence,
# resection with the range), gather the chunks and chain them to the body frame.


rule check_inputs:
    # SBET and pulses read completely before any long job; every job depends on this one
    input:
        sbet=INPUTS["sbet"],
        pulses=INPUTS["pulses"],
    output:
        WORK / "inputs.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "check_inputs.log",
    benchmark:
        OUT / "benchmarks" / "check_inputs.tsv"
    script:
        "../scripts/check_inputs.py"


rule unpack_bag:
    # a ROS 1 part with bz2/lz4 chunks (rosbag compress): hashed, then decompressed once into an
    # uncompressed copy that every reading job maps zero-copy; deleted when they are done
    input:
        bag=lambda wc: FLIGHT.bags[int(wc.part)],
        inputs=WORK / "inputs.h5",
    output:
        unpacked=temp(WORK / "unpacked" / "part_{part}.bag"),
        hash=WORK / "hashes" / "part_{part}.json",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "unpack_bag_{part}.log",
    benchmark:
        OUT / "benchmarks" / "unpack_bag_{part}.tsv"
    wildcard_constraints:
        part=r"\d+",
    script:
        "../scripts/unpack_bag.py"


rule decode_ranges:
    input:
        bags=READ_BAG_FILES,
        calibration=INPUTS["calibration"],
        inputs=WORK / "inputs.h5",
    output:
        WORK / "{side}" / "ranges.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "decode_ranges_{side}.log",
    benchmark:
        OUT / "benchmarks" / "decode_ranges_{side}.tsv"
    wildcard_constraints:
        side="ant[12]",
    script:
        "../scripts/decode_ranges.py"


rule estimate_nominal:
    input:
        bags=READ_BAG_FILES,
        calibration=INPUTS["calibration"],
        ranges=WORK / "{side}" / "ranges.h5",
    output:
        WORK / "{side}" / "nominal.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "estimate_nominal_{side}.log",
    benchmark:
        OUT / "benchmarks" / "estimate_nominal_{side}.tsv"
    wildcard_constraints:
        side="ant[12]",
    script:
        "../scripts/estimate_nominal.py"


rule measure_frames:
    input:
        bags=READ_BAG_FILES,
        calibration=INPUTS["calibration"],
        ranges=WORK / "{side}" / "ranges.h5",
        nominal=WORK / "{side}" / "nominal.h5",
    output:
        WORK / "{side}" / "chunk_{chunk}.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "measure_frames_{side}_{chunk}.log",
    benchmark:
        OUT / "benchmarks" / "measure_frames_{side}_{chunk}.tsv"
    wildcard_constraints:
        side="ant[12]",
        chunk=r"\d+",
    resources:
        mem_mb=2000,
        runtime=60,
    script:
        "../scripts/measure_frames.py"


rule chain_frames:
    input:
        chunks=expand(WORK / "{{side}}" / "chunk_{chunk}.h5", chunk=CHUNKS),
        calibration=INPUTS["calibration"],
    output:
        WORK / "{side}" / "frames.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "chain_frames_{side}.log",
    benchmark:
        OUT / "benchmarks" / "chain_frames_{side}.tsv"
    wildcard_constraints:
        side="ant[12]",
    script:
        "../scripts/chain_frames.py"
