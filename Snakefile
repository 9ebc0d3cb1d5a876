# Dynamic-baseline pipeline: recorded flight in, baseline product out (see README.md, docs/).
#
#   snakemake --cores N --configfile FLIGHT.yaml
#
# The flight config (ICD section 4) is the Snakemake config; it is validated once, here, before
# any job starts (workflow/rules/common.smk).

include: "workflow/rules/common.smk"
include: "workflow/rules/measure.smk"
include: "workflow/rules/products.smk"
include: "workflow/rules/report.smk"


report: "workflow/report/workflow.rst"


rule all:
    input:
        OUT / "baseline.h5",
        OUT / "trajectories.h5",
        OUT / "report",
    default_target: True
