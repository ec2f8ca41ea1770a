"""The one Celery app of the workers: `celery -A workers.app worker`, or `curiosity worker`."""

from service.config import get_settings
from service.jobs.broker import make_celery

app = make_celery(get_settings())
app.conf.include = ["workers.tasks"]
