"""The interaction dataset in standard formats: which records an export holds (records), where its
files go and an import's come from (places), the Hugging Face parquet layout (hf), WebDataset tar
shards (wds), and one export with its dataset card (export). Written by the CLI and by export jobs
on workers; the API process imports only `records` (the request path loads no format library)."""
