//! (module under construction; placeholder so the events branch builds — take the owner's version on merge)
