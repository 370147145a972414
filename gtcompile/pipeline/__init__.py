"""The build pipeline (the package behind ``gtcompile.build`` and ``gtcompile build``)."""
from gtcompile.pipeline.paths import dataset_root, store_location
from gtcompile.pipeline.plan import BuildPlan, plan_build
from gtcompile.pipeline.sample import SampleResult, file_sha256, process_sample
from gtcompile.pipeline.summary import BuildSummary

__all__ = ["plan_build", "BuildPlan", "process_sample", "SampleResult", "BuildSummary",
           "file_sha256", "store_location", "dataset_root"]
