"""Parts of the independent simulator (tests.diagnosis.indep_sim); no dds_model code."""
