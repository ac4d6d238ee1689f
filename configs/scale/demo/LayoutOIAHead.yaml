# Demo scale: as OIAHead's.
base: OIAHead.yaml
