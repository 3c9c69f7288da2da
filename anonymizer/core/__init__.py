"""What every stage shares: errors, hashing, stage artifacts, records, pseudonyms."""
