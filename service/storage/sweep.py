"""Orphan blobs: written before a record whose transaction never committed (a crash, a conflict
lost in a race). Content addressing makes them harmless; this reclaims their space."""

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.storage.blobs import BlobStore
from service.storage.tables import Blob, GalleryAddition, InteractionImage, Job, TrainedModel


def sweep_orphans(session: Session, blobs: BlobStore, *, grace_s: float = 3600, dry_run: bool = False) -> list[str]:
    """Remove blobs older than `grace_s` (a younger one's record may be committing) that no image
    link, job checkpoint, model (checkpoint, artifacts, retrieval index) or gallery addition refers
    to, with their rows; the keys removed."""
    referenced = set(session.scalars(select(InteractionImage.sha256).distinct()))
    referenced |= set(session.scalars(select(Job.checkpoint).where(Job.checkpoint.is_not(None))))
    for checkpoint, artifacts, gallery in session.execute(
            select(TrainedModel.checkpoint, TrainedModel.artifacts, TrainedModel.gallery)):
        referenced |= {checkpoint, *(artifacts or {}).values()}
        if gallery:  # the retrieval index and its rows (service.serving.gallery)
            referenced |= {gallery.get("index"), gallery.get("rows")}
    for vectors, rows in session.execute(select(GalleryAddition.vectors, GalleryAddition.rows)):
        referenced |= {vectors, rows}  # what API processes added to a gallery since
    orphans = [key for key in blobs.keys(older_than_s=grace_s) if key not in referenced]
    if not dry_run and orphans:
        for start in range(0, len(orphans), 500):
            chunk = orphans[start : start + 500]
            session.execute(Blob.__table__.delete().where(Blob.sha256.in_(chunk)))
        session.commit()
        for key in orphans:
            blobs.delete(key)
    return orphans
