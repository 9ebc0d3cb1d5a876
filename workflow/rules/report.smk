# The QC report of every run (docs/cli.md): <output_dir>/report/index.html with PNG figures.
# The figures also enter `snakemake --configfile FLIGHT.yaml --report report.html`.


rule write_report:
    # every file the report reads, and no other (pipeline.report.write_report is given these;
    # it reads no trajectories.h5, ranges or logs)
    input:
        baseline=OUT / "baseline.h5",
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
        calibration=INPUTS["calibration"],
    output:
        report(
            directory(OUT / "report"),
            patterns=["{name}.png"],
            caption="../report/figure.rst",
            category="Quality control",
        ),
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "write_report.log",
    benchmark:
        OUT / "benchmarks" / "write_report.tsv"
    script:
        "../scripts/write_report.py"
