"""Putting stored data right (admin): quarantine a record, so that no later job's snapshot holds
it, or delete it with its image links. Its images then go with `curiosity blobs sweep` once no
other record, checkpoint or model refers to them."""

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from curiosity.service.errors import NotFound
from curiosity.service.storage.tables import Interaction, InteractionImage, JobRecord
from curiosity.service.timestamps import iso, utcnow


def _get(session: Session, interaction_id: str) -> Interaction:
    row = session.scalar(select(Interaction).where(Interaction.id == interaction_id))
    if row is None:
        raise NotFound(f"no interaction with id {interaction_id}", field="id")
    return row


def quarantine(session: Session, interaction_id: str, *, reason: str = "") -> dict:
    """Keep the record but out of every later snapshot (jobs already running keep theirs)."""
    row = _get(session, interaction_id)
    if row.quarantined_at is None:
        row.quarantined_at, row.quarantine_reason = utcnow(), reason[:256]
    session.commit()
    return {
        "id": row.id,
        "quarantined_at": iso(row.quarantined_at),
        "reason": row.quarantine_reason or "",
    }


def delete_record(session: Session, interaction_id: str) -> dict:
    """The record, its image links and its places in job snapshots, gone in one transaction."""
    row = _get(session, interaction_id)
    seq, shas = row.seq, [link.sha256 for link in row.images]
    session.execute(delete(JobRecord).where(JobRecord.interaction_seq == seq))
    session.execute(delete(InteractionImage).where(InteractionImage.interaction_seq == seq))
    session.execute(delete(Interaction).where(Interaction.seq == seq))
    session.commit()
    return {"id": interaction_id, "deleted": True, "images": shas}
