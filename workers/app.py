"""The one Celery app of the workers: `celery -A curiosity.workers.app worker`,
or `curiosity worker`."""

from curiosity.service.config import get_settings
from curiosity.service.jobs.broker import make_celery

app = make_celery(get_settings())
app.conf.include = ["curiosity.workers.tasks"]
